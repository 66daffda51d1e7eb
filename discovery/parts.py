"""One view of an object a frame: a cluster's members boxed inside a bigger member of their frame.

A cluster stands for one object, and an object appears once in a frame. The proposals come at
several scales, so a frame often gives an object a whole box and, inside it, a box of a part
of it (a bottle's body without its neck, a box's front face); the part looks like the object
and joins its cluster, but it is no view of the whole and, scored against the object's box,
lies under the 0.5 IoU that would put it on the object. A member mostly inside a bigger member
of its cluster and frame that it does not match (IoU under ``max_iou``) is such a part and
leaves the cluster. Two whole views of one object at two scales overlap at a higher IoU and
both stay.
"""

from __future__ import annotations

import numpy as np

from mapping.geometry import box_intersections


def parts_dropped(
    labels: np.ndarray,
    frames: np.ndarray,
    boxes_xyxy_px: np.ndarray,
    inside_share: float = 0.8,
    max_iou: float = 0.5,
) -> np.ndarray:
    """(N,) ``labels`` with each member (>= 0) set to -1 whose (4,) box in ``boxes_xyxy_px``
    (N, 4) lies at least ``inside_share`` of its area inside the box of a bigger member of
    its cluster in its frame (``frames``, N) at an IoU under ``max_iou``; ``inside_share``
    0 leaves the labels as they are."""
    labels = np.asarray(labels)
    out = labels.copy()
    if inside_share <= 0:
        return out
    boxes = np.asarray(boxes_xyxy_px, np.float64).reshape(-1, 4)
    member = np.flatnonzero(labels >= 0)
    order = member[np.lexsort((frames[member], labels[member]))]
    keys = np.stack([labels[order], frames[order]], axis=1)
    starts = np.flatnonzero(np.r_[True, (keys[1:] != keys[:-1]).any(axis=1)])
    for ids in np.split(order, starts[1:]):
        if len(ids) > 1:
            out[ids[_parts(boxes[ids], inside_share, max_iou)]] = -1
    return out


def _parts(boxes: np.ndarray, inside_share: float, max_iou: float) -> np.ndarray:
    """(M,) bool: which of one frame's (M, 4) boxes of one cluster are parts of a bigger one."""
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    inside = box_intersections(boxes[:, :2], boxes[:, 2:], boxes[:, :2], boxes[:, 2:])
    union = area[:, None] + area[None] - inside
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(area[:, None] > 0, inside / area[:, None], 0.0)
        iou = np.where(union > 0, inside / union, 0.0)
    part_of = (area[None, :] > area[:, None]) & (share >= inside_share)
    return (part_of & (iou < max_iou)).any(axis=1)
