"""Flat-kernel mean-shift, vectorised and chunked in torch: scikit-learn's algorithm, fast.

scikit-learn's ``MeanShift`` climbs from every seed with one radius query per iteration, in
Python: minutes for 20,000 embeddings; its bin seeding puts every 128-d unit vector into a few
bins near the origin. This runs the same climbs for a chunk of seeds at once as matrix
products, on CUDA when there is one, and then follows scikit-learn step for step: a seed stops
when its mean moves by at most 1e-3 of the bandwidth (or after ``max_iter``), converged means
are ranked by how many points lay within the bandwidth, a mean within the bandwidth of a
stronger one is dropped, and every point takes its nearest remaining centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True, eq=False)
class MeanShiftResult:
    """``centres`` (K,D), strongest first; ``labels`` (N,) the centre each point is nearest;
    ``strength`` (K,) points within the bandwidth of each centre when it converged;
    ``iterations`` (S,) of each seed's climb."""

    centres: np.ndarray
    labels: np.ndarray
    strength: np.ndarray
    iterations: np.ndarray


class MeanShift:
    """Flat-kernel mean-shift with every point as a seed (or ``seeds`` given)."""

    def __init__(
        self,
        bandwidth: float,
        max_iter: int = 300,
        chunk: int = 2048,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if bandwidth <= 0:
            raise ValueError(f"bandwidth must be positive, got {bandwidth}")
        self.bandwidth = bandwidth
        self.max_iter = max_iter
        self.chunk = chunk
        self.device = torch.device(device)
        self.dtype = dtype

    def fit(self, points: np.ndarray, seeds: np.ndarray | None = None) -> MeanShiftResult:
        x = torch.as_tensor(np.asarray(points), dtype=self.dtype, device=self.device)
        start = x if seeds is None else torch.as_tensor(seeds, dtype=self.dtype, device=x.device)
        means, counts, iterations = [], [], []
        for part in torch.split(start, self.chunk):
            m, c, it = self._climb(x, part.clone())
            means.append(m)
            counts.append(c)
            iterations.append(it)
        means, counts = torch.cat(means), torch.cat(counts)
        centres, strength = self._distinct(means[counts > 0], counts[counts > 0])
        labels = torch.cdist(x, centres).argmin(dim=1) if len(centres) else torch.zeros(0)
        return MeanShiftResult(
            centres.cpu().numpy(),
            labels.cpu().numpy().astype(np.int64),
            strength.cpu().numpy().astype(np.int64),
            torch.cat(iterations).cpu().numpy(),
        )

    def _climb(self, x: torch.Tensor, mean: torch.Tensor):
        """Every seed of the chunk climbed until it stops; scikit-learn's per-seed loop."""
        stop = 1e-3 * self.bandwidth
        count = torch.zeros(len(mean), dtype=torch.long, device=x.device)
        iterations = torch.zeros(len(mean), dtype=torch.long, device=x.device)
        active = torch.arange(len(mean), device=x.device)
        done = 0
        while len(active):
            old = mean[active]
            within = (torch.cdist(old, x) <= self.bandwidth).to(self.dtype)
            n = within.sum(dim=1)
            empty = n == 0  # scikit-learn stops such a seed without moving it
            new = (within @ x) / n.clamp(min=1)[:, None]
            new[empty] = old[empty]
            mean[active] = new
            count[active] = n.long()
            settled = (
                empty | (torch.linalg.norm(new - old, dim=1) <= stop) | (done >= self.max_iter)
            )
            iterations[active[~settled]] += 1
            active = active[~settled]
            done += 1
        return mean, count, iterations

    def _distinct(self, means: torch.Tensor, counts: torch.Tensor):
        """Means ranked by strength (ties: the larger mean in lexicographic order, as
        scikit-learn sorts); each drops the weaker means within the bandwidth of it, found by
        scikit-learn's radius query (no seeds x seeds distance matrix)."""
        from sklearn.neighbors import NearestNeighbors

        if len(means) == 0:
            return means, counts
        order = _lexsort_descending(means, counts)
        means, counts = means[order], counts[order]
        flat = means.cpu().numpy()
        index = NearestNeighbors(radius=self.bandwidth).fit(flat)
        keep = np.ones(len(flat), dtype=bool)
        # Radius queries batched by block (one query each was minutes on 10,000 distinct means),
        # a block at a time so the neighbour lists stay small where every mean is near.
        for first in range(0, len(flat), self.chunk):
            block = first + np.flatnonzero(keep[first : first + self.chunk])
            if not len(block):
                continue
            near = index.radius_neighbors(flat[block], return_distance=False)
            for i, neighbours in zip(block, near):
                if keep[i]:
                    keep[neighbours] = False
                    keep[i] = True
        chosen = torch.as_tensor(np.flatnonzero(keep), device=means.device)
        return means[chosen], counts[chosen]


def _lexsort_descending(means: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Indices sorting by (count, mean's coordinates) descending, as Python's tuple sort."""
    keys = [means[:, d].cpu().numpy() for d in range(means.shape[1] - 1, -1, -1)]
    order = np.lexsort([*keys, counts.cpu().numpy()])[::-1]
    return torch.as_tensor(order.copy(), device=means.device)


def drop_small(labels: np.ndarray, min_members: int) -> np.ndarray:
    """Labels with clusters under ``min_members`` points set to -1, the rest renumbered 0..K-1
    by decreasing size (ties: the lower old label first)."""
    labels = np.asarray(labels)
    ids, sizes = np.unique(labels[labels >= 0], return_counts=True)
    if not len(ids):
        return np.full(labels.shape, -1, np.int64)
    big = sizes >= min_members
    kept = ids[big][np.lexsort((ids[big], -sizes[big]))]
    renumbered = np.full(int(ids.max()) + 1 if len(ids) else 0, -1, np.int64)
    renumbered[kept] = np.arange(len(kept))
    return np.where(labels >= 0, renumbered[np.maximum(labels, 0)], -1)
