"""Class-agnostic object proposals: one interface (frame in, boxes with scores out), three sources.

Every source returns ``Proposals``; ``finished`` applies what all of them share: the paper's
size filter (100x75 px at 1920x1080, scaled to the frame), non-maximum suppression and the cap
on proposals a frame, best score first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mapping.frame import Frame
from mapping.geometry import box_iou, min_box_size_px


@dataclass(frozen=True, eq=False)
class Proposals:
    """The proposals of one frame: ``boxes_xyxy_px`` (N,4) float32 in pixel-edge coordinates,
    ``scores`` (N,) float32 (higher = more object-like), best first."""

    boxes_xyxy_px: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty() -> Proposals:
        return Proposals(np.zeros((0, 4), np.float32), np.zeros(0, np.float32))


class ProposalSource(Protocol):
    """Anything that proposes boxes for a frame. ``per_frame``: a frame's proposals depend on
    that frame alone, whichever process makes them, and the source pickles (frames may then
    be proposed in several processes at once)."""

    name: str
    per_frame: bool

    def propose(self, frame: Frame) -> Proposals: ...


def large_enough(boxes_xyxy_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """Which boxes (N,) pass the paper's size filter for a ``width`` x ``height`` frame."""
    min_w, min_h = min_box_size_px(width, height)
    boxes = np.asarray(boxes_xyxy_px, dtype=np.float64).reshape(-1, 4)
    return ((boxes[:, 2] - boxes[:, 0]) >= min_w) & ((boxes[:, 3] - boxes[:, 1]) >= min_h)


def nms_keep(boxes_xyxy_px: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression at ``iou``, best score first."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    overlaps = box_iou(boxes_xyxy_px[order], boxes_xyxy_px[order])
    suppressed = np.zeros(len(order), dtype=bool)
    for rank in range(len(order)):
        if not suppressed[rank]:
            suppressed[rank + 1 :] |= overlaps[rank, rank + 1 :] > iou
    return order[~suppressed]


def finished(
    boxes_xyxy_px: np.ndarray,
    scores: np.ndarray,
    width: int,
    height: int,
    nms_iou: float | None,
    max_count: int,
) -> Proposals:
    """Boxes clipped to the image, size-filtered, suppressed and capped, best first."""
    boxes = np.asarray(boxes_xyxy_px, dtype=np.float32).reshape(-1, 4).copy()
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    np.clip(boxes[:, 0::2], 0, width, out=boxes[:, 0::2])
    np.clip(boxes[:, 1::2], 0, height, out=boxes[:, 1::2])
    keep = np.flatnonzero(large_enough(boxes, width, height))
    boxes, scores = boxes[keep], scores[keep]
    if nms_iou is not None:
        keep = nms_keep(boxes, scores, nms_iou)
    else:
        keep = np.argsort(-scores, kind="stable")
    keep = keep[:max_count]
    return Proposals(np.ascontiguousarray(boxes[keep]), np.ascontiguousarray(scores[keep]))


class GtProposals:
    """The annotated boxes as proposals (score 1): the upper bound for ablations."""

    name = "gt"
    per_frame = False  # reading the boxes costs less than starting a worker

    def __init__(self, max_count: int = 100) -> None:
        self.max_count = max_count

    def propose(self, frame: Frame) -> Proposals:
        boxes = np.array([b.box_xyxy_px for b in frame.boxes if not b.ignored], np.float32)
        h, w = frame.depth_m.shape
        return finished(boxes, np.ones(len(boxes), np.float32), w, h, None, self.max_count)
