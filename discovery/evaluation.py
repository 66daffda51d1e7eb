"""Discovery scored as the paper scores it, against the proposals' ground-truth instances.

For each annotated instance with proposals on it, its dominant cluster is the one holding most
of those proposals; precision is the share of that cluster's proposals on the instance, recall
the share of the instance's proposals inside that cluster; both are averaged over instances.
Proposals in no cluster (dropped as too small) count against recall; proposals on boxes under
the size filter (ignored) are left out of both. ``min_proposals`` leaves out the instances with
fewer proposals: with clusters under ``min_members`` dropped, an instance seen fewer times can
never be found, whatever the embedding (its proposals still count against other instances'
precision).
"""

from __future__ import annotations

import numpy as np

from perception.table import IGNORED


def discovery_scores(labels: np.ndarray, gt_instance: np.ndarray, min_proposals: int = 1) -> dict:
    """``labels`` (N,) cluster of each proposal (-1: none), ``gt_instance`` (N,) its instance
    (> 0), background (0) or ignored (-1). Mean precision and recall over the instances with at
    least ``min_proposals`` proposals, and each one's figures."""
    labels, gt_instance = np.asarray(labels), np.asarray(gt_instance)
    counted = gt_instance != IGNORED
    per_instance = {}
    for instance in np.unique(gt_instance[gt_instance > 0]):
        on = gt_instance == instance
        if on.sum() < min_proposals:
            continue
        clustered = labels[on & (labels >= 0)]
        if len(clustered) == 0:
            per_instance[int(instance)] = {"cluster": None, "precision": 0.0, "recall": 0.0}
            continue
        ids, sizes = np.unique(clustered, return_counts=True)
        dominant = int(ids[np.argmax(sizes)])  # ties: the lower cluster id
        members = (labels == dominant) & counted
        per_instance[int(instance)] = {
            "cluster": dominant,
            "precision": float(sizes.max() / members.sum()),
            "recall": float(sizes.max() / on.sum()),
        }
    if not per_instance:
        return {"precision": None, "recall": None, "instances": 0, "per_instance": {}}
    return {
        "precision": float(np.mean([v["precision"] for v in per_instance.values()])),
        "recall": float(np.mean([v["recall"] for v in per_instance.values()])),
        "instances": len(per_instance),
        "per_instance": per_instance,
    }
