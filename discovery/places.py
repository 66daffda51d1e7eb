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


def joined_fragments(
    labels: np.ndarray,
    vectors: np.ndarray,
    centres_m: np.ndarray,
    min_members: int,
    radius_m: float,
    max_distance: float,
) -> np.ndarray:
    """(N,) labels with the fragments of ``labels`` (clusters of fewer than ``min_members``,
    which the least cluster size would drop) joined where they stand in one place and look
    alike: a fragment's place is the median of its members' ``centres_m`` (N, 3; NaN rows
    left out, a fragment with none never joins), its look the mean of their ``vectors``
    (N, D); two fragments join when their places lie within ``radius_m`` and their looks
    within ``max_distance``, in chains. A joined fragment takes its lowest label; clusters
    of ``min_members`` or more are left as they are.

    A small bandwidth keeps look-alikes apart but cuts an object seen from many sides into
    fragments too small to keep; the place tells the pieces of one object from look-alikes
    elsewhere. Joining fragments to a kept cluster too (tried on tuning worlds) let an
    object's neighbour into it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    labels = np.asarray(labels)
    ids, inverse, sizes = np.unique(labels[labels >= 0], return_inverse=True, return_counts=True)
    fragments = np.flatnonzero(sizes < min_members)
    if len(fragments) < 2:
        return labels.copy()
    member = np.flatnonzero(labels >= 0)
    groups = np.split(member[np.argsort(inverse, kind="stable")], np.cumsum(sizes)[:-1])
    places, looks = _places_and_looks(
        [groups[f] for f in fragments], np.asarray(centres_m, np.float64), np.asarray(vectors)
    )
    placed = np.flatnonzero(np.isfinite(places).all(axis=1))
    near = cKDTree(places[placed]).query_pairs(radius_m, output_type="ndarray")
    a, b = placed[near[:, 0]], placed[near[:, 1]]
    alike = np.linalg.norm(looks[a] - looks[b], axis=1) <= max_distance
    graph = coo_matrix(
        (np.ones(int(alike.sum())), (a[alike], b[alike])), shape=(len(fragments),) * 2
    )
    _, component = connected_components(graph, directed=False)
    # ids and fragments ascend, so a component's first fragment holds its lowest label.
    _, first = np.unique(component, return_index=True)
    new_id = ids.copy()
    new_id[fragments] = ids[fragments[first[component]]]
    out = labels.copy()
    out[member] = new_id[inverse]
    return out


def _places_and_looks(groups: list[np.ndarray], centres_m: np.ndarray, vectors: np.ndarray):
    """(G, 3) median centre (NaN: none) and (G, D) mean vector of each group of proposal ids."""
    places = np.full((len(groups), 3), np.nan)
    looks = np.zeros((len(groups), vectors.shape[1]))
    for k, ids in enumerate(groups):
        looks[k] = vectors[ids].mean(axis=0)
        centres = centres_m[ids][np.isfinite(centres_m[ids]).all(axis=1)]
        if len(centres):
            places[k] = np.median(centres, axis=0)
    return places, looks
