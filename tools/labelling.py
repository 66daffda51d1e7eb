"""Naming whole clusters (SSOD-Cluster's labelling step): ``labels.yaml`` and ``ssod label``.

``labels.yaml`` in a run folder: ``clusters`` maps a cluster id of ``clusters.json`` to the name
a person gave it, ``skipped`` lists the clusters they looked at and left unnamed. ``label``
shows each cluster's crops (a PNG per cluster under ``label_views/``) and asks for a name; the
file is rewritten after every answer, so stopping part-way keeps what was named and a rerun goes
on from the first cluster not yet answered.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from mapping import imageio
from mapping.errors import InputError
from perception.table import PROPOSALS, ProposalTable
from tools.config import SsodConfig
from tools.discovery_stage import CLUSTERS, cluster_montage, read_clusters
from tools.runs import run_sequence

LABELS = "labels.yaml"
STOP = "q"


def read_labels(path: Path) -> dict:
    """``{"clusters": {id: name}, "skipped": [id, ...]}`` from a labels file, or a clear error."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no labels file here: `ssod label RUN` writes one")
    try:
        document = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError:
        raise InputError(path, "not valid YAML") from None
    if not isinstance(document, dict) or set(document) - {"clusters", "skipped"}:
        raise InputError(path, "expected the keys 'clusters' (id: name) and 'skipped' (ids)")
    clusters = document.get("clusters") or {}
    skipped = document.get("skipped") or []
    if not isinstance(clusters, dict) or not isinstance(skipped, list):
        raise InputError(path, "'clusters' must map ids to names and 'skipped' list ids")
    try:
        named = {int(c): str(n).strip() for c, n in clusters.items()}
        skipped = [int(c) for c in skipped]
    except (TypeError, ValueError):
        raise InputError(path, "cluster ids must be integers") from None
    if any(not n for n in named.values()):
        raise InputError(path, "a cluster has an empty name (list it under 'skipped' instead)")
    return {"clusters": named, "skipped": skipped}


def write_labels(path: Path, clusters: dict[int, str], skipped: list[int]) -> None:
    document = {"clusters": {int(c): n for c, n in sorted(clusters.items())},
                "skipped": sorted(int(c) for c in skipped)}  # fmt: skip
    text = "# cluster id -> name, written by ssod label\n" + yaml.safe_dump(
        document, sort_keys=False, allow_unicode=True
    )
    imageio.atomic_write_text(path, text)


def label(
    run: Path,
    config: SsodConfig,
    ask: Callable[[str, str], str],
    tell: Callable[[str], None],
    redo: bool = False,
    limit: int | None = None,
) -> dict:
    """Ask a name for each cluster of the run (the kept ones largest first, then the small
    ones the same way): ``ask(question, default)``
    returns the answer, '' to skip, ``q`` to stop. Returns the labels as written."""
    run = Path(run)
    seq = run_sequence(run, config)
    table = ProposalTable.read(run / PROPOSALS, len(seq))
    cluster, _ = read_clusters(run / CLUSTERS, len(table))
    path = run / LABELS
    named, skipped = {}, []
    if path.is_file():
        previous = read_labels(path)
        named, skipped = previous["clusters"], previous["skipped"]
    order = np.unique(cluster[cluster >= 0]).tolist()[: limit or None]  # ids as listed
    views = run / "label_views"
    views.mkdir(exist_ok=True)
    for c in order:
        answered = c in named or c in skipped
        if answered and not redo:
            continue
        image = views / f"cluster_{c:04d}.png"
        row = cluster_montage(seq, table, np.where(cluster == c, 0, -1), config.discovery)
        if row is not None:
            imageio.atomic_write_bytes(image, row)
        tell(f"cluster {c}: {int((cluster == c).sum())} boxes, crops in {image}")
        answer = ask(f"name of cluster {c} (Enter: skip, {STOP}: stop)", named.get(c, "")).strip()
        if answer == STOP:
            break
        named.pop(c, None)
        skipped = [s for s in skipped if s != c]
        if answer:
            named[c] = answer
        else:
            skipped.append(c)
        write_labels(path, named, skipped)
    if not path.is_file():
        write_labels(path, named, skipped)
    return {"clusters": named, "skipped": skipped}
