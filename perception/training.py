"""Training the embedding by the self-supervision: a thin core with one ``step`` method.

The loss is pytorch-metric-learning's ``TripletMarginLoss`` (margin 1.0), handed the sampled
triplets as an explicit ``indices_tuple``: its label-based miners would take two views of one
object that association did not link for different objects. ``negatives="in_step"`` pairs
each (anchor, positive) with every crop of the step in the anchor's frame that does not overlap
the anchor (the sampler's ``with_every_negative``), where the paper's draw gives one.
``negatives="miner"`` is an option to measure against them: labels from association's connected
components within the step, and PML's ``TripletMarginMiner`` choosing the triplets. Adam at lr
1e-4, decayed by 0.94 every ``decay_every`` steps. ``state``/``load_state`` checkpoint
everything a resumed run needs to go on exactly as if it had never stopped (weights, optimiser,
schedule, random generators).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import get_args

import numpy as np
import torch
from pytorch_metric_learning import losses, miners

from perception.embedder import BoxBatch, Embedder
from perception.sampler import Negatives, Triplets, TripletSampler

Inputs = Callable[[np.ndarray, np.random.Generator | None], BoxBatch]


@dataclass(frozen=True)
class TrainingSettings:
    """Hyper-parameters of the embedding's training (the paper's, where it gives them)."""

    steps: int = 2000
    lr: float = 1e-4
    decay: float = 0.94
    decay_every: int = 1000
    margin: float = 1.0
    negatives: Negatives = "same_frame"
    seed: int = 0

    def __post_init__(self) -> None:
        kinds = get_args(Negatives)
        if self.negatives not in kinds:
            raise ValueError(f"negatives must be one of {kinds}, got {self.negatives!r}")


class Trainer:
    """Embedder, optimiser, schedule and sampler; ``step()`` trains on one sampled location."""

    def __init__(
        self,
        model: Embedder,
        sampler: TripletSampler,
        inputs: Inputs,
        settings: TrainingSettings,
        device: torch.device,
    ) -> None:
        self.model = model.to(device)
        self.sampler = sampler
        self.inputs = inputs
        self.settings = settings
        self.device = device
        trainable = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(trainable, lr=settings.lr)
        self.schedule = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=settings.decay_every, gamma=settings.decay
        )
        self.loss = losses.TripletMarginLoss(margin=settings.margin)
        self.miner = (
            miners.TripletMarginMiner(margin=settings.margin, type_of_triplets="semihard")
            if settings.negatives == "miner"
            else None
        )
        self.rng = np.random.default_rng(settings.seed)
        torch.manual_seed(settings.seed)
        self.step_count = 0
        self.losses: list[float] = []

    def step(self) -> float:
        """One optimisation step; returns its loss."""
        self.model.train()
        triplets = self.sampler.sample(self.rng)
        if self.settings.negatives == "in_step":
            triplets = self.sampler.with_every_negative(triplets)
        ids = triplets.ids
        batch = self.inputs(ids, self.rng)
        embeddings = self.model(on_device(batch, self.device))
        indices = self._indices(triplets, ids, embeddings)
        loss = self.loss(embeddings, indices_tuple=indices)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.schedule.step()
        self.step_count += 1
        self.losses.append(float(loss.detach()))
        return self.losses[-1]

    def _indices(self, triplets: Triplets, ids: np.ndarray, embeddings: torch.Tensor):
        position = {int(p): n for n, p in enumerate(ids)}
        if self.miner is None:
            return tuple(
                torch.tensor([position[int(p)] for p in column], device=self.device)
                for column in (triplets.anchor, triplets.positive, triplets.negative)
            )
        labels = torch.as_tensor(_components(ids, triplets), device=self.device)
        return self.miner(embeddings, labels)

    def state(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "step": self.step_count,
            "losses": list(self.losses),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        self.step_count = int(state["step"])
        self.losses = list(state["losses"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])


def _components(ids: np.ndarray, triplets: Triplets) -> np.ndarray:
    """Pseudo-labels of the step's proposals: the connected components of its positive pairs."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    position = {int(p): n for n, p in enumerate(ids)}
    rows = [position[int(a)] for a in triplets.anchor]
    cols = [position[int(p)] for p in triplets.positive]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    return connected_components(graph, directed=False)[1]


def on_device(batch: BoxBatch, device: torch.device) -> BoxBatch:
    if device.type == "cpu":
        return batch
    return BoxBatch(
        crops=None if batch.crops is None else batch.crops.to(device, non_blocking=True),
        images=tuple(i.to(device) for i in batch.images),
        boxes=tuple(b.to(device) for b in batch.boxes),
    )


@torch.no_grad()
def embed_all(
    model: Embedder,
    inputs: Inputs,
    count: int,
    device: torch.device,
    batch_size: int = 256,
    groups: list[np.ndarray] | None = None,
) -> np.ndarray:
    """(count, dim) float32 embeddings of proposal ids 0..count-1, in batches (or, for image
    embedders, in ``groups`` of ids sharing a frame)."""
    model.eval().to(device)
    out = np.zeros((count, model.dim), np.float32)
    chunks = (
        groups
        if groups is not None
        else np.array_split(np.arange(count), max(1, -(-count // batch_size)))
    )
    for ids in chunks:
        if len(ids):
            out[ids] = model(on_device(inputs(ids, None), device)).cpu().numpy()
    return out
