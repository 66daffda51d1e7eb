"""What moved between two scans of one home: objects matched by embedding and position.

Objects of scan A and of scan B (B's centroids already brought into A's frame) are matched one
to one (Hungarian assignment, scipy) on the distance of their mean embeddings plus a small
position term that settles look-alikes; a pair counts only when its embeddings lie within
``max_embedding_distance``. A matched object is ``stayed`` when its centroid moved at most
``stay_radius_m``, else ``moved`` by that distance; an object of A without a partner is
``missing`` from B, one of B without a partner ``new``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Change:
    """One object's fate: ``a`` / ``b`` its index in scan A's / B's objects (None where it has
    no partner), ``status`` stayed|moved|missing|new, ``distance_m`` its centroid's move."""

    a: int | None
    b: int | None
    status: str
    distance_m: float | None


def changes(
    embeddings_a: np.ndarray,
    centroids_a_m: np.ndarray,
    embeddings_b: np.ndarray,
    centroids_b_in_a_m: np.ndarray,
    max_embedding_distance: float = 0.8,
    stay_radius_m: float = 0.1,
    position_weight: float = 0.25,
    position_scale_m: float = 1.0,
) -> list[Change]:
    """The fate of every object of both scans, A's objects first in their order, then B's new
    ones."""
    from scipy.optimize import linear_sum_assignment

    na, nb = len(embeddings_a), len(embeddings_b)
    pairs: list[tuple[int, int]] = []
    if na and nb:
        emb = np.linalg.norm(embeddings_a[:, None, :] - embeddings_b[None, :, :], axis=2)
        moved = np.linalg.norm(centroids_a_m[:, None, :] - centroids_b_in_a_m[None, :, :], axis=2)
        cost = emb + position_weight * np.minimum(moved / position_scale_m, 1.0)
        for i, j in zip(*linear_sum_assignment(cost)):
            if emb[i, j] <= max_embedding_distance:
                pairs.append((int(i), int(j)))
    partner = dict(pairs)
    out = []
    for i in range(na):
        if i not in partner:
            out.append(Change(i, None, "missing", None))
            continue
        j = partner[i]
        d = float(np.linalg.norm(centroids_a_m[i] - centroids_b_in_a_m[j]))
        out.append(Change(i, j, "stayed" if d <= stay_radius_m else "moved", d))
    taken = set(partner.values())
    out += [Change(None, j, "new", None) for j in range(nb) if j not in taken]
    return out


def moved_scores(reported: dict[int, str], truly_moved: set[int], present: set[int]) -> dict:
    """Precision and recall of the ``moved`` verdicts over instances: ``reported`` maps an
    instance to the status its scan-A object got, ``truly_moved`` holds the instances that did
    move, ``present`` those with an object in both scans' maps (the ones a verdict can be
    right about: a moved instance of them reported missing or stayed is a miss)."""
    said = {i for i, s in reported.items() if s == "moved"}
    should = truly_moved & present
    return {
        "precision": len(said & truly_moved) / len(said) if said else None,
        "recall": len(said & should) / len(should) if should else None,
        "reported_moved": len(said),
        "truly_moved": len(should),
        "judged": len(present),
    }
