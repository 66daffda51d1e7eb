"""Embedding networks: a proposal in, a 128-d L2-normalised vector out, two kinds behind one
interface.

- ``cnn`` (default): a small CNN on RGB (optionally + depth) crops, trained from scratch;
- ``frcnn``: the paper's: Faster R-CNN RoI-head features on the whole image, backbone and RPN
  frozen, the box head fine-tuned, the classifier replaced by an FC projection and L2 norm.

Both take a ``BoxBatch``; ``input_kind`` says whether it must hold crops or images and boxes.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional

from perception.frcnn import faster_rcnn


@dataclass(frozen=True, eq=False)
class BoxBatch:
    """Proposals to embed: ``crops`` (N,C,S,S) float32 normalised, for crop embedders; or
    ``images`` (each (3,H,W) float32 in [0,1]) and ``boxes`` (each (n_i,4) pixel-edge xyxy),
    for image embedders, the embeddings coming out in image order, box order within."""

    crops: torch.Tensor | None = None
    images: tuple[torch.Tensor, ...] = field(default_factory=tuple)
    boxes: tuple[torch.Tensor, ...] = field(default_factory=tuple)


class Embedder(nn.Module, metaclass=ABCMeta):
    """The interface: ``forward(batch) -> (N, dim)`` unit-length embeddings."""

    kind: str = ""
    input_kind: str = "crops"  # "crops" or "images"

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    @abstractmethod
    def forward(self, batch: BoxBatch) -> torch.Tensor: ...

    @abstractmethod
    def config(self) -> dict:
        """The constructor's keyword arguments, saved in ``embedder.pt`` to rebuild it."""


def _block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class CnnEmbedder(Embedder):
    """A small CNN on crops: strided 3x3 blocks, global average pooling, an FC projection.

    Sized so that a step of 64 crops at 64x64, forward and backward, fits about 0.1 s on two
    CPU cores (the project's host on a fast hour; 0.28 s on its slow hours of 2026-12-25, 62 %
    of it in the convolutions' backward pass).
    """

    kind = "cnn"
    input_kind = "crops"

    def __init__(self, dim: int = 128, in_channels: int = 3, width: int = 32) -> None:
        super().__init__(dim)
        self.in_channels = in_channels
        self.width = width
        w = width
        self.features = nn.Sequential(
            _block(in_channels, w, 2),  # 32x32
            _block(w, 2 * w, 2),  # 16x16
            _block(2 * w, 2 * w, 1),
            _block(2 * w, 4 * w, 2),  # 8x8
            _block(4 * w, 4 * w, 2),  # 4x4
        )
        self.projection = nn.Linear(4 * w, dim)
        # oneDNN's CPU convolutions run ~1.4x faster on channels-last tensors (measured at
        # 64x64 crops, 2 cores); the weights keep that layout through .to() and checkpoints.
        self.to(memory_format=torch.channels_last)

    def forward(self, batch: BoxBatch) -> torch.Tensor:
        crops = batch.crops.contiguous(memory_format=torch.channels_last)
        pooled = self.features(crops).mean(dim=(2, 3))
        return functional.normalize(self.projection(pooled), dim=1)

    def config(self) -> dict:
        return {"dim": self.dim, "in_channels": self.in_channels, "width": self.width}


class FrcnnEmbedder(Embedder):
    """The paper's embedder: RoI-pooled FPN features through the (fine-tuned) box head.

    The backbone and RPN stay frozen (no gradients, eval mode); the two-layer box head is
    trained, and an FC projection + L2 norm replaces the classifier.
    """

    kind = "frcnn"
    input_kind = "images"

    def __init__(
        self, dim: int = 128, weights: str | Path | None = None, min_size: int = 800
    ) -> None:
        super().__init__(dim)
        self.min_size = min_size
        detector = faster_rcnn(weights, min_size=min_size)
        self.transform = detector.transform
        self.backbone = detector.backbone
        self.roi_pool = detector.roi_heads.box_roi_pool
        self.box_head = detector.roi_heads.box_head
        self.projection = nn.Linear(self.box_head.fc7.out_features, dim)
        for p in self.backbone.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> FrcnnEmbedder:
        super().train(mode)
        self.backbone.eval()  # frozen: its batch statistics never move
        return self

    def forward(self, batch: BoxBatch) -> torch.Tensor:
        images, _ = self.transform(list(batch.images))
        scaled = []
        for box, original, (h, w) in zip(batch.boxes, batch.images, images.image_sizes):
            sy, sx = h / original.shape[1], w / original.shape[2]
            scaled.append(box.to(images.tensors.dtype) * box.new_tensor([sx, sy, sx, sy]))
        with torch.no_grad():
            features = self.backbone(images.tensors)
        pooled = self.roi_pool(features, scaled, images.image_sizes)
        return functional.normalize(self.projection(self.box_head(pooled)), dim=1)

    def config(self) -> dict:
        # The saved state dict holds every weight, so rebuilding needs no weights file.
        return {"dim": self.dim, "weights": "random", "min_size": self.min_size}


KINDS: dict[str, type[Embedder]] = {"cnn": CnnEmbedder, "frcnn": FrcnnEmbedder}


def rebuilt(kind: str, config: dict) -> Embedder:
    """An embedder of ``kind`` built from its saved ``config()``."""
    return KINDS[kind](**config)
