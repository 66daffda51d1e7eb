"""Detections and ground truth in COCO's formats, and AP at IoU 0.5 per instance by pycocotools.

Each annotated instance is a COCO category (the paper's mAP is per instance), each frame an
image (its id the frame index). Ground-truth boxes under the size filter are written as
``iscrowd`` regions, which COCOeval neither counts as misses nor lets a detection on them count
as a false positive: the same "ignored" the rest of ssod uses.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from mapping.frame import BoxAnnotation


@dataclass(frozen=True, eq=False)
class Detections:
    """Labelled, scored boxes: ``frame`` (N,) int64 image ids, ``boxes_xyxy_px`` (N,4)
    float32, ``instance`` (N,) int64 category (instance) ids, ``score`` (N,) float32."""

    frame: np.ndarray
    boxes_xyxy_px: np.ndarray
    instance: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)


@dataclass(frozen=True)
class CocoImage:
    """One frame as COCO sees it: id (the frame index), file name, size, ground-truth boxes."""

    id: int
    file_name: str
    width: int
    height: int
    boxes: tuple[BoxAnnotation, ...]


def ground_truth(images: Iterable[CocoImage], instances: Mapping[int, tuple[str, str]]) -> dict:
    """A COCO ground-truth document; ``instances`` maps instance id to (name, category)."""
    doc_images, annotations = [], []
    for image in images:
        doc_images.append(
            {"id": image.id, "file_name": image.file_name,
             "width": image.width, "height": image.height}
        )  # fmt: skip
        for box in image.boxes:
            if box.instance_id not in instances:
                continue
            x0, y0, x1, y1 = (float(v) for v in box.box_xyxy_px)
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": image.id,
                    "category_id": int(box.instance_id),
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": int(box.ignored),
                }
            )
    categories = [
        {"id": int(i), "name": name, "supercategory": category}
        for i, (name, category) in sorted(instances.items())
    ]
    return {"images": doc_images, "annotations": annotations, "categories": categories}


def results(detections: Detections) -> list[dict]:
    """COCO's results format: one ``{image_id, category_id, bbox (xywh), score}`` per box."""
    out = []
    for f, box, c, s in zip(
        detections.frame, detections.boxes_xyxy_px, detections.instance, detections.score
    ):
        x0, y0, x1, y1 = (round(float(v), 2) for v in box)
        out.append(
            {"image_id": int(f), "category_id": int(c),
             "bbox": [x0, y0, round(x1 - x0, 2), round(y1 - y0, 2)],
             "score": round(float(s), 5)}
        )  # fmt: skip
    return out


def ap50_per_category(
    gt: dict, detections: list[dict], categories: Iterable[int] | None = None
) -> dict[int, float | None]:
    """AP at IoU 0.5 (COCO's 101-point interpolation, all areas, up to 100 boxes an image) of
    each category in ``categories`` (default: all of ``gt``'s); None for one without ground
    truth."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    wanted = [c["id"] for c in gt["categories"]] if categories is None else list(categories)
    if not wanted:
        return {}
    has_gt = {a["category_id"] for a in gt["annotations"] if not a["iscrowd"]}
    if not detections:
        return {int(c): (0.0 if c in has_gt else None) for c in wanted}
    # pycocotools prints its progress; the caller reports the figures itself.
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = {**gt, "annotations": [dict(a) for a in gt["annotations"]]}
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes([dict(d) for d in detections])
        evaluation = COCOeval(coco_gt, coco_dt, iouType="bbox")
        evaluation.params.catIds = wanted
        evaluation.params.iouThrs = np.array([0.5])
        evaluation.params.maxDets = [100]
        # Only the all-areas range is read below: the other three would cost 3x the matching.
        evaluation.params.areaRng = evaluation.params.areaRng[:1]
        evaluation.params.areaRngLbl = evaluation.params.areaRngLbl[:1]
        evaluation.evaluate()
        evaluation.accumulate()
    precision = evaluation.eval["precision"]  # (iou, recall, category, area, max dets)
    out = {}
    for k, c in enumerate(evaluation.params.catIds):
        p = precision[0, :, k, 0, -1]
        out[int(c)] = float(np.clip(p, 0, None).mean()) if c in has_gt else None
    return out


def mean_ap(per_category: Mapping[int, float | None]) -> float | None:
    """The mean over categories with ground truth; None when there is none."""
    values = [v for v in per_category.values() if v is not None]
    return float(np.mean(values)) if values else None
