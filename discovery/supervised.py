"""The supervised few-shot baseline: the same embedding network trained with labels.

Where SSOD-Dist only embeds its ``k`` labelled boxes per instance, this baseline learns from
them: the embedder (from the same initialisation self-supervision starts from) and a linear
softmax head over its unit-length output are trained by cross-entropy on the labelled boxes and
background proposals of the labelled frames, with the training augmentation. What it detects
with is the trained embedder plus a ``LinearHead``, as SSOD-Cluster's detector.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from discovery.fewshot import BACKGROUND, LinearHead
from perception.embedder import BoxBatch, Embedder
from perception.training import on_device

Inputs = Callable[[np.ndarray, np.random.Generator | None], BoxBatch]


@dataclass(frozen=True)
class SupervisedSettings:
    """Cross-entropy training: ``steps`` of ``batch`` boxes (half objects, half background),
    Adam at ``lr``, sampling and augmentation seeded by ``seed``."""

    steps: int = 300
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0


def train_supervised(
    model: Embedder,
    inputs: Inputs,
    rows: np.ndarray,
    labels: np.ndarray,
    settings: SupervisedSettings,
    device: torch.device,
) -> tuple[Embedder, LinearHead, list[float]]:
    """(trained embedder, its head, loss per step) from input ``rows`` (M,) and their ``labels``
    (M,) class ids, ``BACKGROUND`` for background; ``inputs(ids, rng)`` gives augmented batches."""
    rows, labels = np.asarray(rows, np.int64), np.asarray(labels, np.int64)
    classes = np.unique(np.append(labels, BACKGROUND))
    target = np.searchsorted(classes, labels)
    objects, background = np.flatnonzero(labels != BACKGROUND), np.flatnonzero(labels == BACKGROUND)
    if len(objects) == 0:
        raise ValueError("no labelled object boxes to train on")
    rng = np.random.default_rng(settings.seed)
    torch.manual_seed(settings.seed)
    head = nn.Linear(model.dim, len(classes)).to(device)
    model.to(device).train()
    optimiser = torch.optim.Adam([*model.parameters(), *head.parameters()], lr=settings.lr)
    # Unit vectors give logits of at most |w|: a fixed temperature lets the head be confident.
    scale = 10.0
    losses = []
    for _ in range(settings.steps):
        half = settings.batch // 2 if len(background) else settings.batch
        picked = rng.choice(objects, half)
        if len(background):
            picked = np.concatenate([picked, rng.choice(background, settings.batch - half)])
        picked = picked[np.argsort(rows[picked], kind="stable")]  # image embedders go by id
        logits = head(model(on_device(inputs(rows[picked], rng), device))) * scale
        loss = nn.functional.cross_entropy(logits, torch.from_numpy(target[picked]).to(device))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    model.eval()
    weight = head.weight.detach().cpu().numpy().astype(np.float64) * scale
    bias = head.bias.detach().cpu().numpy().astype(np.float64) * scale
    return model.cpu(), LinearHead(weight, bias, classes), losses
