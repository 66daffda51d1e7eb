"""Few-shot detection by fine-tuning torchvision Faster R-CNN (``fewshot.cluster_detector:
frcnn`` and ``fewshot.supervised_frcnn``): the detector built from the config, trained on
labelled boxes of the training scan, run over every frame of a scan, and kept in a detector
file.

The paper's SSOD-Cluster detector is this one. It needs COCO weights to mean anything (random
weights are what the tests run) and is slow on a CPU at 800 pixels; the default detectors are
the heads over the embeddings.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from discovery import coco
from discovery.frcnn_detector import FinetuneSettings, by_frame, detections, finetune, with_classes
from mapping.sequence import Sequence
from perception.frcnn import faster_rcnn
from tools.config import FewshotConfig

Progress = Callable[..., None]


def new_detector(cfg: FewshotConfig, classes: np.ndarray):
    """Faster R-CNN from ``fewshot.frcnn_weights`` with a box predictor for ``classes``."""
    weights = cfg.frcnn_weights
    return with_classes(
        faster_rcnn(None if weights is None else str(weights), min_size=cfg.frcnn_min_size),
        np.unique(classes),
        cfg.frcnn_proposals,
    )


def trained_detector(
    seq: Sequence,
    frame: np.ndarray,
    boxes_xyxy_px: np.ndarray,
    labels: np.ndarray,
    cfg: FewshotConfig,
    seed: int,
    device,
):
    """A detector fine-tuned on labelled boxes of ``seq`` (rows: frame index, box, class id);
    the unlabelled rest of those frames is what its RPN and head learn as background."""
    model = new_detector(cfg, labels)
    settings = FinetuneSettings(steps=cfg.frcnn_steps, lr=cfg.frcnn_lr, seed=seed)
    finetune(model, lambda f: seq.frame(f).rgb, by_frame(frame, boxes_xyxy_px, labels),
             settings, device)  # fmt: skip
    return model


def scan_detections(
    model, seq: Sequence, device, progress: Progress | None = None
) -> coco.Detections:
    """The detector run over every frame of ``seq``."""
    model.to(device).eval()
    frames, boxes, labels, scores = [], [], [], []
    for frame in seq:
        b, c, s = detections(model, frame.rgb, device)
        frames.append(np.full(len(b), frame.index, np.int64))
        boxes.append(b.reshape(-1, 4))
        labels.append(c)
        scores.append(s)
        if progress:
            progress("frcnn", frame.index + 1, len(seq))
    return coco.Detections(
        np.concatenate(frames),
        np.concatenate(boxes).astype(np.float32),
        np.concatenate(labels).astype(np.int64),
        np.concatenate(scores).astype(np.float32),
    )


def detector_record(model, cfg: FewshotConfig) -> dict:
    """What a detector file keeps of a fine-tuned Faster R-CNN (all of it: the file stands
    alone, without the weights it started from)."""
    import torch

    return {
        "classes": torch.from_numpy(np.asarray(model.ssod_classes)),
        "min_size": cfg.frcnn_min_size,
        "proposals": cfg.frcnn_proposals,
        "state": model.state_dict(),
    }


def detector_from_record(record: dict):
    """The fine-tuned Faster R-CNN a detector file holds."""
    from perception.frcnn import RANDOM

    model = with_classes(faster_rcnn(RANDOM, min_size=int(record["min_size"])),
                         record["classes"].numpy(), int(record["proposals"]))  # fmt: skip
    model.load_state_dict(record["state"])
    return model.eval()
