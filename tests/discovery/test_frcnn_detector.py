"""Faster R-CNN fine-tuned on labelled boxes (random weights here: no hub on these machines)."""

from __future__ import annotations

import numpy as np
import torch

from discovery.frcnn_detector import (
    FinetuneSettings,
    FrameBoxes,
    by_frame,
    detections,
    finetune,
    with_classes,
)
from perception.frcnn import RANDOM, faster_rcnn


def test_finetuning_trains_the_heads_only_and_detects_known_classes():
    torch.manual_seed(0)
    model = with_classes(faster_rcnn(RANDOM, min_size=96), np.array([4, 9]), proposals=20)
    frames = {}
    labelled = []
    for f in range(3):
        rgb = np.full((96, 128, 3), 90, np.uint8)
        rgb[20:60, 30 + 10 * f : 70 + 10 * f] = (200, 40, 40)
        frames[f] = rgb
        labelled.append(FrameBoxes(f, np.array([[30 + 10 * f, 20, 70 + 10 * f, 60]], np.float32),
                                   np.array([9 if f else 4])))  # fmt: skip
    frozen = {n: p.clone() for n, p in model.backbone.named_parameters()}
    head = model.roi_heads.box_predictor.cls_score.weight.clone()
    losses = finetune(model, frames.__getitem__, labelled, FinetuneSettings(steps=2), "cpu")
    assert len(losses) == 2 and np.isfinite(losses).all()
    assert all(torch.equal(p, frozen[n]) for n, p in model.backbone.named_parameters())
    assert not torch.equal(model.roi_heads.box_predictor.cls_score.weight, head)
    boxes, labels, scores = detections(model, frames[0], "cpu")
    assert boxes.shape[1:] == (4,) and len(boxes) == len(labels) == len(scores)
    assert set(labels.tolist()) <= {4, 9}


def test_by_frame_groups_rows_in_frame_order():
    boxes = np.arange(16, dtype=np.float32).reshape(4, 4)
    grouped = by_frame(np.array([5, 2, 5, 2]), boxes, np.array([1, 2, 3, 4]))
    assert [g.frame for g in grouped] == [2, 5]
    assert np.array_equal(grouped[0].boxes_xyxy_px, boxes[[1, 3]])
    assert grouped[1].labels.tolist() == [1, 3]
