"""COCO ground truth and results, and AP at IoU 0.5 through pycocotools."""

from __future__ import annotations

import numpy as np
import pytest

from discovery import coco
from mapping.frame import BoxAnnotation


def _box(xyxy, instance, ignored=False):
    return BoxAnnotation(tuple(float(v) for v in xyxy), instance, "can", 1, None, ignored)


def _direct_ap(tp: np.ndarray, scores: np.ndarray, positives: int) -> float:
    """COCO's 101-point interpolated AP from ranked true/false positive flags, by hand."""
    order = np.argsort(-scores, kind="mergesort")
    tp = tp[order].astype(float)
    recall = np.cumsum(tp) / positives
    precision = np.cumsum(tp) / np.arange(1, len(tp) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    thresholds = np.linspace(0, 1, 101)
    at = np.searchsorted(recall, thresholds, side="left")
    return float(np.mean([envelope[i] if i < len(envelope) else 0.0 for i in at]))


def test_hand_computed_ap():
    # Two true boxes; ranked detections TP (0.9), FP (0.8), TP (0.7): AP = (51 + 50 * 2/3) / 101.
    images = [
        coco.CocoImage(0, "a", 100, 100, (_box([0, 0, 10, 10], 1), _box([50, 50, 60, 60], 1)))
    ]
    gt = coco.ground_truth(images, {1: ("can_01", "can")})
    dets = coco.Detections(
        np.array([0, 0, 0]),
        np.array([[0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]], np.float32),
        np.array([1, 1, 1]),
        np.array([0.9, 0.8, 0.7], np.float32),
    )
    ap = coco.ap50_per_category(gt, coco.results(dets))
    assert abs(ap[1] - (51 + 50 * 2 / 3) / 101) < 1e-9


def test_pycocotools_agrees_with_a_direct_computation():
    rng = np.random.default_rng(3)
    images, truths = [], []
    for i in range(6):
        boxes = tuple(_box([20 * k, 10, 20 * k + 15, 40], 1) for k in range(rng.integers(1, 4)))
        images.append(coco.CocoImage(i, f"f{i}", 200, 100, boxes))
        truths.append(boxes)
    frames, boxes, tp = [], [], []
    for i, truth in enumerate(truths):
        for b in truth:  # a hit on each true box, some found twice (the second is a false positive)
            for dup in range(rng.integers(1, 3)):
                frames.append(i)
                boxes.append(b.box_xyxy_px)
                tp.append(dup == 0)
        frames.append(i)  # and one box on nothing
        boxes.append((150, 60, 190, 95))
        tp.append(False)
    scores = rng.random(len(frames)).astype(np.float32)
    dets = coco.Detections(np.array(frames), np.array(boxes, np.float32), np.ones(len(frames), int),
                           scores)  # fmt: skip
    # A duplicate is the false positive only when it ranks below its twin: rank the flags so.
    tp = np.array(tp)
    for i, truth in enumerate(truths):
        for b in truth:
            same = [
                n for n in range(len(frames)) if frames[n] == i and tuple(boxes[n]) == b.box_xyxy_px
            ]
            best = max(same, key=lambda n: scores[n])
            tp[same] = False
            tp[best] = True
    positives = sum(len(t) for t in truths)
    ap = coco.ap50_per_category(coco.ground_truth(images, {1: ("x", "can")}), coco.results(dets))
    assert abs(ap[1] - _direct_ap(tp, scores, positives)) < 1e-6


def test_ignored_boxes_are_neither_misses_nor_false_positives():
    images = [
        coco.CocoImage(0, "a", 100, 100, (_box([0, 0, 10, 10], 1), _box([50, 50, 54, 54], 1, True)))
    ]
    gt = coco.ground_truth(images, {1: ("can_01", "can")})
    assert [a["iscrowd"] for a in gt["annotations"]] == [0, 1]
    boxes = np.array([[0, 0, 10, 10], [50, 50, 54, 54]], np.float32)
    hit = coco.Detections(np.array([0, 0]), boxes, np.array([1, 1]), np.array([0.5, 0.9]))
    assert coco.ap50_per_category(gt, coco.results(hit))[1] == pytest.approx(1.0)


def test_no_detections_and_categories_without_ground_truth():
    images = [coco.CocoImage(0, "a", 100, 100, (_box([0, 0, 10, 10], 1),))]
    gt = coco.ground_truth(images, {1: ("a", "can"), 2: ("b", "box")})
    assert coco.ap50_per_category(gt, []) == {1: 0.0, 2: None}
    wrong = coco.Detections(np.array([0]), np.array([[0, 0, 10, 10]], np.float32), np.array([2]),
                            np.array([0.9], np.float32))  # fmt: skip
    ap = coco.ap50_per_category(gt, coco.results(wrong))
    assert ap == {1: 0.0, 2: None} and coco.mean_ap(ap) == 0.0
