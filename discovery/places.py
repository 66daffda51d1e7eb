"""Discovery's second cue, place: one object stands in one place while a scan is recorded.

Appearance alone joins look-alikes (two mugs, a mug and a patch of wall of its colour) into one
cluster wherever they stand. Every proposal also has a place, the 3D centre of its foreground
depth in the map frame, from the same depth and poses association runs on; an appearance
cluster whose members stand in several places is several objects. Each cluster is split into
the single-linkage components of its members' centres: members within ``radius_m`` of one
another chain into one place (scikit-learn's DBSCAN with one sample a core). A member without a
centre (its frame lost by the trajectory, its box without depth) has only its appearance to go
by: it joins the place most of its cluster stands in, and a cluster none of whose members has
a centre stays whole. Leaving them out would lose objects: on a tuning world whose estimated
trajectory lost 11 of 300 frames, two instances seen in 8 and 10 frames fell under the least
cluster size that way.
"""

from __future__ import annotations

import numpy as np


def split_by_place(labels: np.ndarray, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) labels with each cluster (>= 0) of ``labels`` (N,) split into the places of its
    members' ``centres_m`` (N, 3) (NaN rows: no centre, put in the cluster's largest place;
    ties: the first); pieces numbered from 0 by cluster, then by DBSCAN's component order."""
    from sklearn.cluster import DBSCAN

    labels, centres_m = np.asarray(labels), np.asarray(centres_m, np.float64)
    if radius_m <= 0:
        raise ValueError(f"radius_m must be positive, got {radius_m}")
    out = np.full(len(labels), -1, np.int64)
    placed = np.isfinite(centres_m).all(axis=1)
    pieces = 0
    for c in np.unique(labels[labels >= 0]):
        ids = np.flatnonzero((labels == c) & placed)
        if not len(ids):  # appearance is all there is to go by
            out[labels == c] = pieces
            pieces += 1
            continue
        component = DBSCAN(eps=radius_m, min_samples=1).fit(centres_m[ids]).labels_
        out[(labels == c) & ~placed] = pieces + int(np.bincount(component).argmax())
        out[ids] = pieces + component
        pieces += int(component.max()) + 1
    return out
