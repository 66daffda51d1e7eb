import numpy as np
import pytest

from discovery.evaluation import discovery_scores


def test_scores_equal_hand_computed_values():
    # Instance 1: 4 proposals, 3 in cluster 0 (which also holds one background proposal and
    # an ignored one), 1 in no cluster. Instance 2: 2 proposals, split over clusters 1 and 2
    # (the tie goes to the lower cluster, 1, which holds 3 proposals in all).
    labels = np.array([0, 0, 0, -1, 0, 0, 1, 2, 1, 1])
    gt = np.array([1, 1, 1, 1, 0, -1, 2, 2, 0, 0])
    s = discovery_scores(labels, gt)
    assert s["per_instance"][1] == {"cluster": 0, "precision": 0.75, "recall": 0.75}
    assert s["per_instance"][2]["cluster"] == 1
    assert s["per_instance"][2]["precision"] == pytest.approx(1 / 3)
    assert s["per_instance"][2]["recall"] == 0.5
    assert s["precision"] == pytest.approx((0.75 + 1 / 3) / 2)
    assert s["recall"] == pytest.approx(0.625)
    assert s["instances"] == 2


def test_an_instance_in_no_cluster_scores_zero_and_no_instances_score_none():
    s = discovery_scores(np.array([-1, -1, 0]), np.array([3, 3, 0]))
    assert s["per_instance"][3] == {"cluster": None, "precision": 0.0, "recall": 0.0}
    assert discovery_scores(np.array([0, 0]), np.array([0, 0]))["precision"] is None


def test_instances_with_too_few_proposals_can_be_left_out():
    labels = np.array([0, 0, 0, 1, -1, 0])
    gt = np.array([1, 1, 1, 2, 3, 0])
    every = discovery_scores(labels, gt)
    assert every["instances"] == 3
    # Instance 2 (one proposal) and 3 (one, unclustered) cannot fill a cluster of two.
    found = discovery_scores(labels, gt, min_proposals=2)
    assert found["instances"] == 1 and set(found["per_instance"]) == {1}
    assert found["precision"] == 0.75 and found["recall"] == 1.0
