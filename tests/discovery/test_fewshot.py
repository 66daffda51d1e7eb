"""SSOD-Dist's nearest labelled embedding, the cluster head, and the oracle's cluster names."""

from __future__ import annotations

import numpy as np
import pytest

from discovery import coco
from discovery.fewshot import (
    BACKGROUND,
    NearestExamples,
    draw_examples,
    fit_head,
    oracle_names,
)
from mapping.frame import BoxAnnotation


def _world(rng, instances=6, frames=20, dim=16, noise=0.05):
    """Frames each showing some instances (a proposal on each, plus two on background) and
    embeddings: an instance's views near its own unit vector, background far from all."""
    centres = np.eye(dim)[:instances]
    images, frame, boxes, truth = [], [], [], []
    for f in range(frames):
        shown = rng.choice(instances, 3, replace=False) + 1
        annotations = []
        for k, inst in enumerate(shown):
            box = (30.0 * k, 0.0, 30.0 * k + 20, 20.0)
            annotations.append(BoxAnnotation(box, int(inst), "can", 1))
            frame.append(f)
            boxes.append(box)
            truth.append(int(inst))
        for k in range(2):
            frame.append(f)
            boxes.append((100.0 + 40 * k, 50.0, 130.0 + 40 * k, 80.0))
            truth.append(0)
        images.append(coco.CocoImage(f, f"f{f}", 200, 100, tuple(annotations)))
    truth = np.array(truth)
    vectors = np.where(truth[:, None] > 0, centres[np.maximum(truth, 1) - 1], 0.0)
    vectors[truth == 0, instances:] = rng.normal(size=((truth == 0).sum(), dim - instances))
    vectors += rng.normal(scale=noise, size=vectors.shape)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    instances_named = {i: (f"obj_{i}", "can") for i in range(1, instances + 1)}
    return images, np.array(frame), np.array(boxes, np.float32), truth, vectors, instances_named


def _map(images, frame, boxes, classified, named) -> float:
    gt = coco.ground_truth(images, named)
    found = coco.results(coco.Detections(frame, boxes, *classified))
    return coco.mean_ap(coco.ap50_per_category(gt, found))


def test_well_separated_embeddings_reach_map_one():
    rng = np.random.default_rng(0)
    images, frame, boxes, truth, vectors, named = _world(rng)
    labelled = draw_examples(truth, [1], rng)[1]
    dist = NearestExamples(vectors[labelled], truth[labelled])
    assert _map(images, frame, boxes, dist.classify(vectors), named) == pytest.approx(1.0)


def test_shuffled_labels_score_near_zero():
    rng = np.random.default_rng(1)
    images, frame, boxes, truth, vectors, named = _world(rng)
    labelled = draw_examples(truth, [3], rng)[3]
    ids = np.unique(truth[labelled])
    shuffled = dict(zip(ids, np.roll(ids, 1)))  # every instance named as another
    dist = NearestExamples(vectors[labelled], np.array([shuffled[t] for t in truth[labelled]]))
    assert _map(images, frame, boxes, dist.classify(vectors), named) < 0.05


def test_scores_are_two_minus_distance():
    examples = np.array([[1.0, 0.0], [0.0, 1.0]])
    labels, scores = NearestExamples(examples, np.array([4, 7])).classify(np.array([[0.6, 0.8]]))
    assert labels.tolist() == [7] and scores[0] == pytest.approx(2 - np.hypot(0.6, 0.2), abs=1e-6)


def test_draws_take_k_boxes_of_each_instance_nested_over_k():
    instance = np.array([0, 1, 1, 1, 2, 2, 0, 3, 1, 1, 2])
    for seed in range(20):
        drawn = draw_examples(instance, [1, 2, 4], np.random.default_rng(seed))
        for k, expected in ((1, {1: 1, 2: 1, 3: 1}), (2, {1: 2, 2: 2, 3: 1}),
                            (4, {1: 4, 2: 3, 3: 1})):  # fmt: skip
            picked = drawn[k]
            assert dict(zip(*np.unique(instance[picked], return_counts=True))) == expected
            assert 0 not in instance[picked] and list(picked) == sorted(set(picked))
        assert set(drawn[1]) <= set(drawn[2]) <= set(drawn[4])
    ones = set()
    for s in range(20):
        picked = draw_examples(instance, [1], np.random.default_rng(s))[1]
        ones |= {int(i) for i in picked if instance[i] == 1}
    assert ones == {1, 2, 3, 8, 9}  # instance 1's box is drawn at random among its five


def test_head_separates_named_objects_from_background():
    rng = np.random.default_rng(2)
    images, frame, boxes, truth, vectors, named = _world(rng, instances=4)
    head = fit_head(vectors, truth, seed=0)
    assert BACKGROUND in head.classes.tolist()
    labels, scores = head.classify(vectors)
    assert (labels[truth > 0] == truth[truth > 0]).all()
    assert scores[truth > 0].min() > scores[truth == 0].max()
    assert _map(images, frame, boxes, (labels, scores), named) == pytest.approx(1.0)


def test_nearest_members_rank_queries_nearer_background_last():
    rng = np.random.default_rng(4)
    images, frame, boxes, truth, vectors, named = _world(rng, instances=4)
    members = NearestExamples(vectors, truth)  # background proposals are examples too
    labels, scores = members.classify(vectors)
    assert (labels > 0).all()  # every query keeps an object's label
    assert (labels[truth > 0] == truth[truth > 0]).all()
    assert scores[truth > 0].min() > 0 > scores[truth == 0].max()
    assert _map(images, frame, boxes, (labels, scores), named) == pytest.approx(1.0)
    # A query between: nearer background it falls below every query nearer an object.
    objects = NearestExamples(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([7, BACKGROUND]))
    labels, scores = objects.classify(np.array([[1.0, 0.1], [0.1, 1.0], [0.0, -1.0]]))
    assert labels.tolist() == [7, 7, 7]
    np.testing.assert_allclose(scores[:2], [2 - 0.1, 2 - np.hypot(1.0, 0.9) - 2], rtol=1e-6)
    assert scores[2] == pytest.approx(2 - np.sqrt(2))  # far from both, but nearer the object
    only = NearestExamples(np.array([[1.0, 0.0]]), np.array([7]))
    assert only.classify(np.array([[0.0, 1.0]]))[1][0] == pytest.approx(2 - np.sqrt(2))


def test_two_class_head_keeps_both_rows():
    x = np.array([[1.0, 0.0]] * 5 + [[0.0, 1.0]] * 5)
    head = fit_head(x, np.array([5] * 5 + [0] * 5))
    assert head.weight.shape == (2, 2)
    labels, scores = head.classify(x)
    assert (labels == 5).all() and scores[:5].min() > 0.5 > scores[5:].max()
    with pytest.raises(ValueError):
        fit_head(x, np.zeros(10, int))


def test_oracle_names_each_dominant_cluster_by_its_majority():
    # Instance 1 mostly in cluster 0; instance 2 split, dominant in cluster 1 which is mostly 3;
    # instance 4's dominant cluster 2 is mostly background: looked at, left unnamed.
    labels = np.array([0, 0, 0, 1, 1, 1, 1, 0, 2, 2, 2, -1])
    gt = np.array([1, 1, 1, 2, 2, 3, 3, 2, 4, 0, 0, 1])
    # cluster 1 holds 2,2,3,3: a tie, broken towards the lower id
    names, spent = oracle_names(labels, gt)
    assert names == {0: 1, 1: 2} and spent == 3
    gt[6] = 3
    gt[3] = 3
    names, spent = oracle_names(labels, gt)
    assert names == {0: 1, 1: 3}
