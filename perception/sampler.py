"""Triplets for the embedding: anchor, its associated box in another frame, and a box of the
anchor's own frame that does not overlap it (a different object, whatever it is).

``with_every_negative`` keeps a step's crops and gives each (anchor, positive) every crop of
the step that is such a box of its anchor's frame, not only the one drawn: the step's crops cost
the forward and backward passes, and most of a step's object crops are, for the anchors of
their frame, negatives never drawn.

A step samples a location (a frame) and the frames near it in pose (its co-visible partners),
as the paper's batches do, and draws triplets among the pairs inside that set of frames, adding
locations until the step has at least ``min_crops`` distinct proposals.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mapping.geometry import box_iou
from perception.association import Pairs
from perception.table import ProposalTable

# How a step's negatives are chosen (perception.training, the config's embedding.negatives);
# written here, not in training, so that tools.config takes it without importing torch.
Negatives = Literal["same_frame", "in_step", "miner"]


@dataclass(frozen=True, eq=False)
class Triplets:
    """(T,) proposal ids of anchors, positives and negatives, and the frames of the step."""

    anchor: np.ndarray
    positive: np.ndarray
    negative: np.ndarray
    frames: np.ndarray

    def __len__(self) -> int:
        return len(self.anchor)

    @property
    def ids(self) -> np.ndarray:
        """The distinct proposals of the step, sorted."""
        return np.unique(np.concatenate([self.anchor, self.positive, self.negative]))


class TripletSampler:
    """Draws a step's triplets from the associated pairs of a sequence."""

    def __init__(
        self,
        table: ProposalTable,
        pairs: Pairs,
        frame_pairs: np.ndarray,
        frames_per_step: int = 24,
        min_crops: int = 64,
        max_triplets: int = 64,
    ) -> None:
        self.table = table
        self.pairs = pairs
        self.frames_per_step = frames_per_step
        self.min_crops = min_crops
        self.max_triplets = max_triplets
        self.first_id = table.first_id
        self._pairs_of: dict[int, list[int]] = defaultdict(list)
        for n, (fa, fb) in enumerate(zip(pairs.frame_a, pairs.frame_b)):
            self._pairs_of[int(fa)].append(n)
            self._pairs_of[int(fb)].append(n)
        self._partners: dict[int, set[int]] = defaultdict(set)
        for fa, fb in frame_pairs:
            self._partners[int(fa)].add(int(fb))
            self._partners[int(fb)].add(int(fa))
        self._apart: dict[int, np.ndarray] = {}
        self._negatives: dict[int, np.ndarray] = {}
        self.locations = np.array(
            sorted(f for f in self._pairs_of if self._has_negatives(f)), np.int64
        )
        if len(self.locations) == 0:
            raise ValueError("no frame has both an associated pair and a non-overlapping box")

    def negatives_of(self, proposal: int) -> np.ndarray:
        """Proposal ids of the same frame whose boxes do not overlap ``proposal``'s at all."""
        if proposal not in self._negatives:
            frame = int(self.table.frame[proposal])
            apart = self._apart_matrix(frame)[proposal - self.first_id[frame]]
            self._negatives[proposal] = self.first_id[frame] + np.flatnonzero(apart)
        return self._negatives[proposal]

    def sample(self, rng: np.random.Generator) -> Triplets:
        anchors, positives, negatives, frames = [], [], [], set()
        crops: set[int] = set()
        for _ in range(8):  # locations added until the step is big enough
            location = int(rng.choice(self.locations))
            partners = sorted(self._partners[location])
            take = min(len(partners), self.frames_per_step - 1)
            chosen = {location, *(int(p) for p in rng.choice(partners, take, replace=False))}
            frames |= chosen
            for n in sorted({n for f in chosen for n in self._pairs_of[f]}):
                if self.pairs.frame_a[n] not in frames or self.pairs.frame_b[n] not in frames:
                    continue
                a, b = int(self.pairs.a[n]), int(self.pairs.b[n])
                for anchor, positive in ((a, b), (b, a)):
                    options = self.negatives_of(anchor)
                    if len(options):
                        anchors.append(anchor)
                        positives.append(positive)
                        negatives.append(int(rng.choice(options)))
            if len(anchors) > self.max_triplets:
                keep = np.sort(rng.choice(len(anchors), self.max_triplets, replace=False))
                anchors, positives, negatives = (
                    [x[i] for i in keep] for x in (anchors, positives, negatives)
                )
            crops = set(anchors) | set(positives) | set(negatives)
            if len(crops) >= self.min_crops:
                break
        return Triplets(
            np.array(anchors, np.int64),
            np.array(positives, np.int64),
            np.array(negatives, np.int64),
            np.array(sorted(frames), np.int64),
        )

    def with_every_negative(self, triplets: Triplets) -> Triplets:
        """``triplets``' (anchor, positive) pairs, each once, with every crop of the step that
        is a negative of the anchor (``negatives_of``): the same crops (``ids``), more triplets."""
        crops = triplets.ids  # sorted and unique, as each negatives_of is: 4x faster intersections
        pairs = sorted(set(zip(triplets.anchor.tolist(), triplets.positive.tolist())))
        rows = np.array(
            [
                (a, p, n)
                for a, p in pairs
                for n in np.intersect1d(self.negatives_of(a), crops, assume_unique=True)
            ],
            np.int64,
        ).reshape(-1, 3)
        return Triplets(*(np.ascontiguousarray(c) for c in rows.T), triplets.frames)

    def _has_negatives(self, frame: int) -> bool:
        return bool(self._apart_matrix(frame).any())

    def _apart_matrix(self, frame: int) -> np.ndarray:
        if frame not in self._apart:
            boxes = self.table.boxes_of(frame)
            # Boxes of positive area that share no area have IoU 0: different objects.
            self._apart[frame] = box_iou(boxes, boxes) == 0
        return self._apart[frame]
