"""A detector the paper's way: torchvision Faster R-CNN, its RPN and box head fine-tuned on
labelled boxes (the named clusters' for SSOD-Cluster, the k drawn boxes for the supervised
baseline), the backbone frozen; the box predictor is replaced by one with the new classes.

Slow on a CPU at torchvision's 800-pixel short side: it is the option that needs COCO weights
and, in practice, a GPU; the default detectors are the heads over the embeddings.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

Image = Callable[[int], np.ndarray]  # frame index -> (H, W, 3) uint8 RGB


@dataclass(frozen=True)
class FinetuneSettings:
    """SGD (momentum 0.9, weight decay 1e-4) for ``steps`` steps of ``images_per_step``
    labelled frames at ``lr``; frames drawn with ``seed``."""

    steps: int = 500
    lr: float = 0.005
    images_per_step: int = 2
    seed: int = 0


@dataclass(frozen=True, eq=False)
class FrameBoxes:
    """The labelled boxes of one frame: ``frame`` index, ``boxes_xyxy_px`` (n,4) float32,
    ``labels`` (n,) int64 class ids (> 0)."""

    frame: int
    boxes_xyxy_px: np.ndarray
    labels: np.ndarray


def with_classes(model, classes: np.ndarray, proposals: int = 300):
    """``model`` with a box predictor for background plus ``classes`` (their order gives the
    predictor's indices 1..C), everything but the RPN and the box head frozen, and the RPN's
    ``proposals`` best boxes of an image through the box head at test time (300, the Faster
    R-CNN paper's; torchvision's 1,000 make the box head the cost of a CPU pass)."""
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor

    inputs = model.roi_heads.box_predictor.cls_score.in_features
    model.roi_heads.box_predictor = FastRCNNPredictor(inputs, len(classes) + 1)
    for p in model.backbone.parameters():
        p.requires_grad_(False)
    model.roi_heads.score_thresh = 0.001  # rank every detection for AP, as COCO evaluation does
    model.roi_heads.detections_per_img = 100
    model.rpn._post_nms_top_n = {**model.rpn._post_nms_top_n, "testing": int(proposals)}
    model.ssod_classes = np.asarray(classes, np.int64)
    return model


def finetune(
    model, image: Image, labelled: list[FrameBoxes], settings: FinetuneSettings, device
) -> list[float]:
    """Fine-tune ``model`` (from ``with_classes``) on the labelled frames; the loss per step."""
    classes = model.ssod_classes
    rng = np.random.default_rng(settings.seed)
    torch.manual_seed(settings.seed)
    model.to(device).train()
    model.backbone.eval()  # frozen: its normalisation statistics stay COCO's
    params = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.SGD(params, lr=settings.lr, momentum=0.9, weight_decay=1e-4)
    losses = []
    for _ in range(settings.steps):
        picked = rng.choice(len(labelled), min(settings.images_per_step, len(labelled)), False)
        images, targets = [], []
        for k in picked:
            item = labelled[int(k)]
            rgb = torch.from_numpy(np.ascontiguousarray(image(item.frame)))
            images.append(rgb.permute(2, 0, 1).float().div(255).to(device))
            index = np.searchsorted(classes, item.labels) + 1
            targets.append({
                "boxes": torch.from_numpy(np.asarray(item.boxes_xyxy_px, np.float32)).to(device),
                "labels": torch.from_numpy(index.astype(np.int64)).to(device),
            })  # fmt: skip
        loss = sum(model(images, targets).values())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    model.eval()
    return losses


@torch.no_grad()
def detections(model, rgb: np.ndarray, device) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (n,4) float32, class ids (n,), scores (n,)) the fine-tuned model (in eval mode,
    on ``device``, as ``finetune`` leaves it) finds in one frame."""
    image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div(255)
    out = model([image.to(device)])[0]
    index = out["labels"].cpu().numpy()
    return (
        out["boxes"].cpu().numpy().astype(np.float32),
        model.ssod_classes[index - 1],
        out["scores"].cpu().numpy().astype(np.float32),
    )


def by_frame(frame: np.ndarray, boxes_xyxy_px: np.ndarray, labels: np.ndarray) -> list[FrameBoxes]:
    """Labelled boxes (one row each) grouped into one ``FrameBoxes`` per frame, frame order."""
    frame = np.asarray(frame, np.int64)
    return [
        FrameBoxes(int(f), np.asarray(boxes_xyxy_px, np.float32)[frame == f],
                   np.asarray(labels, np.int64)[frame == f])
        for f in np.unique(frame)
    ]  # fmt: skip
