"""The discovery stage on a run folder: ``discover``.

Reads ``proposals.csv`` and ``embeddings.npy`` (``ssod embed``), clusters the embeddings by
mean-shift and writes, atomically:

- ``clusters.json``: the bandwidth, the least cluster size, and per cluster its id and
  members (proposal id, frame, frame name, box), largest cluster first; then the ``small``
  clusters (at least ``small_min_members``, under ``min_members``; ids after the kept ones),
  no discovered objects but offered for naming (``ssod label``, SSOD-Cluster's oracle);
- ``cluster_montage.png``: one row of crops per cluster (the largest clusters first);
- with annotations, ``discovery_pr.png`` (precision/recall over the sweep's bandwidths) and
  ``tsne.png`` (a 2-D t-SNE of the embeddings coloured by ground-truth instance);
- metrics ``discovery.*``: ``precision``, ``recall`` and ``instances`` over the instances with
  at least ``min_members`` proposals (the ones a kept cluster can hold), the same over every
  instance (``*_all_instances``, the paper's average), ``clusters``, ``bandwidth``,
  ``clustered`` (proposals in a kept cluster), ``small_clusters``, ``seconds``, and ``sweep``.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from discovery.evaluation import discovery_scores
from discovery.meanshift import MeanShift, drop_small
from discovery.parts import parts_dropped
from discovery.places import joined_fragments, split_by_place
from mapping import imageio
from mapping.errors import InputError
from mapping.geometry import transform_points
from perception.frcnn import device_of
from perception.table import EMBEDDINGS, NO_ANNOTATIONS, PROPOSALS, ProposalTable
from tools.config import DiscoveryConfig, SsodConfig
from tools.figures import png_bytes, pyplot
from tools.perception_stage import object_like, posed_box_points, run_poses
from tools.runs import merge_metrics, run_sequence, write_config

Progress = Callable[..., None]
CLUSTERS = "clusters.json"


def discover(
    run: Path, config: SsodConfig, bandwidth: float | None = None, progress: Progress | None = None
) -> dict:
    """Mean-shift clusters of the run's embeddings, their files and, with annotations, scores."""
    run = Path(run)
    cfg = config.discovery
    bandwidth = cfg.bandwidth if bandwidth is None else bandwidth
    seq = run_sequence(run, config)
    table = ProposalTable.read(run / PROPOSALS, len(seq))
    vectors = read_embeddings(run / EMBEDDINGS, len(table))
    write_config(run, config)
    started = time.perf_counter()
    if progress:
        progress("discover", 0, 1)
    chosen = (
        object_like(seq, table, config.perception.embedding)
        if cfg.objects_only
        else np.ones(len(table), bool)
    )
    centres = proposal_places(run, seq, table, cfg, progress)
    shifted = shifted_labels(vectors, bandwidth, cfg, chosen, centres, table)
    labels = drop_small(shifted, cfg.min_members)
    small = small_clusters(shifted, labels, cfg)
    seconds = time.perf_counter() - started
    imageio.atomic_write_text(
        run / CLUSTERS, clusters_json(table, seq, labels, bandwidth, cfg, small)
    )
    montage = cluster_montage(seq, table, labels, cfg)
    if montage is not None:
        imageio.atomic_write_bytes(run / "cluster_montage.png", montage)
    metrics = {
        "bandwidth": bandwidth,
        "objects_only": cfg.objects_only,
        "place_radius_m": cfg.place_radius_m if centres is not None else 0.0,
        "fragment_radius_m": cfg.fragment_radius_m if centres is not None else 0.0,
        "clusters": _count(labels),
        "clustered": int((labels >= 0).sum()),
        "small_clusters": _count(small) - _count(labels),
        "proposals": len(table),
        "seconds": seconds,
    }
    annotated = table.gt_instance != NO_ANNOTATIONS
    if annotated.any():
        gt = table.gt_instance[annotated]
        scores = discovery_scores(labels[annotated], gt, cfg.min_members)
        metrics.update({k: scores[k] for k in ("precision", "recall", "instances")})
        every = discovery_scores(labels[annotated], gt)
        metrics.update(
            {f"{k}_all_instances": every[k] for k in ("precision", "recall", "instances")}
        )
        sweep = []
        for n, b in enumerate(cfg.sweep):
            swept = labels
            if b != bandwidth:
                shifted_b = shifted_labels(vectors, b, cfg, chosen, centres, table)
                swept = drop_small(shifted_b, cfg.min_members)
            if progress:
                progress("bandwidth sweep", n + 1, len(cfg.sweep))
            s = discovery_scores(swept[annotated], gt, cfg.min_members)
            sweep.append(
                {"bandwidth": b, "precision": s["precision"], "recall": s["recall"],
                 "clusters": int(swept.max() + 1) if len(swept) else 0}
            )  # fmt: skip
        metrics["sweep"] = sweep
        imageio.atomic_write_bytes(run / "discovery_pr.png", pr_curve(sweep, bandwidth))
        if cfg.tsne_points:
            imageio.atomic_write_bytes(
                run / "tsne.png", tsne_plot(vectors[annotated], table.gt_instance[annotated], cfg)
            )
    if progress:
        progress("discover", 1, 1)
    merge_metrics(run, discovery=metrics)
    return metrics


def read_embeddings(path: Path, proposals: int) -> np.ndarray:
    """(N, D) float32 embeddings, one row per proposal, or a clear error."""
    if not path.is_file():
        raise InputError(path, "no embeddings: run `ssod embed` on this run folder first")
    try:
        vectors = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise InputError(path, f"not a .npy array ({err})") from None
    if vectors.ndim != 2 or len(vectors) != proposals:
        raise InputError(
            path, f"shape {vectors.shape} does not match the {proposals} proposals of the table"
        )
    if not np.isfinite(vectors).all():
        raise InputError(path, "holds values that are not finite")
    return vectors.astype(np.float32, copy=False)


def read_cluster_labels(path: Path, proposals: int) -> np.ndarray:
    """(N,) the kept cluster of each proposal in a ``clusters.json`` (-1: none), or a clear
    error: what discovery found, the small clusters left out."""
    labels, kept = read_clusters(path, proposals)
    return np.where(labels < kept, labels, -1)


def read_clusters(path: Path, proposals: int) -> tuple[np.ndarray, int]:
    """((N,) the cluster of each proposal in a ``clusters.json``, its small clusters included
    (-1: none; a file without them has none), how many ids the kept clusters take: the small
    ones' ids lie above them), or a clear error."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no clusters: run `ssod discover` on this run folder first")
    try:
        document = json.loads(path.read_text())
        labels = np.full(proposals, -1, np.int64)
        _label_members(labels, document["clusters"])
        kept = int(labels.max(initial=-1)) + 1
        _label_members(labels, document.get("small", []))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise InputError(path, f"not a clusters.json written by ssod discover ({err})") from None
    return labels, kept


def _label_members(labels: np.ndarray, clusters: list[dict]) -> None:
    """Writes each listed cluster's id into ``labels`` at its members' proposals."""
    for cluster in clusters:
        ids = np.array([m["proposal"] for m in cluster["members"]], np.int64)
        if len(ids) and (ids.min() < 0 or ids.max() >= len(labels)):
            raise ValueError(f"a member lies outside the {len(labels)} proposals")
        labels[ids] = int(cluster["id"])


def small_clusters(every: np.ndarray, kept: np.ndarray, cfg: DiscoveryConfig) -> np.ndarray:
    """(N,) ``kept`` (``drop_small`` of ``every``) with the clusters of ``every`` it dropped
    that hold at least ``small_min_members`` added, numbered after the kept ones by
    decreasing size. An instance seen in few frames has no kept cluster; naming its small
    one is the only way SSOD-Cluster learns it (README, SSOD-Cluster)."""
    least = cfg.small_min_members
    if least == 0 or least >= cfg.min_members:
        return kept.copy()
    dropped = np.where(kept < 0, every, -1)
    small = drop_small(dropped, least)
    return np.where(small >= 0, small + _count(kept), kept)


def shifted_labels(
    vectors: np.ndarray,
    bandwidth: float,
    cfg: DiscoveryConfig,
    chosen: np.ndarray | None = None,
    centres_m: np.ndarray | None = None,
    table: ProposalTable | None = None,
) -> np.ndarray:
    """(N,) mean-shift cluster of each embedding (of the ``chosen`` ones; the rest -1), split
    by the places ``centres_m`` (N, 3) when given and their fragments of one place joined,
    given the proposals' ``table`` each part of a bigger member of its frame left out
    (``parts_dropped``); clusters of any size."""
    labels = np.full(len(vectors), -1, np.int64)
    chosen = np.ones(len(vectors), bool) if chosen is None else chosen
    if not chosen.any():
        return labels
    shift = MeanShift(bandwidth, chunk=cfg.chunk, device=device_of(cfg.device))
    labels[chosen] = shift.fit(vectors[chosen]).labels
    if centres_m is not None:
        labels = split_by_place(labels, centres_m, cfg.place_radius_m)
        if cfg.fragment_radius_m > 0:
            alike = cfg.fragment_bandwidths * bandwidth
            labels = joined_fragments(
                labels, vectors, centres_m, cfg.min_members, cfg.fragment_radius_m, alike
            )
    if table is not None:
        labels = parts_dropped(labels, table.frame, table.boxes_xyxy_px, cfg.part_inside,
                               cfg.part_iou)  # fmt: skip
    return labels


def proposal_places(
    run: Path, seq, table: ProposalTable, cfg: DiscoveryConfig, progress: Progress | None = None
) -> np.ndarray | None:
    """(N, 3) map-frame centre of each proposal's foreground depth (m; NaN where its frame has
    no pose or its box no depth), or None where places are off or the run has no poses."""
    if cfg.place_radius_m == 0:
        return None
    try:
        _, poses = run_poses(run, seq, "run")
    except InputError as err:
        warnings.warn(f"{err}: clusters are split by appearance alone", stacklevel=2)
        return None
    centres = np.full((len(table), 3), np.nan)
    every = np.ones(len(table), bool)
    found = posed_box_points(seq, table, every, poses, cfg.place_depth_width,
                             cfg.place_foreground_m, progress, "places")  # fmt: skip
    for _, T, ids, inside in found:
        centres[ids] = transform_points(T, inside.centres_m())
    return centres


def clusters_json(
    table: ProposalTable, seq, labels: np.ndarray, bandwidth: float, cfg, small: np.ndarray
) -> str:
    """The document: the kept clusters of ``labels``, then the clusters ``small`` adds."""
    kept = _count(labels)
    document = {
        "bandwidth": bandwidth,
        "min_members": cfg.min_members,
        "small_min_members": cfg.small_min_members,
        "sequence": str(getattr(seq, "root", "")),
        "unclustered": int((labels < 0).sum()),
        "clusters": _listed(table, labels, range(kept)),
        "small": _listed(table, small, range(kept, _count(small))),
    }
    return json.dumps(document, indent=1) + "\n"


def _count(labels: np.ndarray) -> int:
    """How many clusters labels numbered 0..K-1 (-1: none) hold."""
    return int(labels.max() + 1) if len(labels) else 0


def _listed(table: ProposalTable, labels: np.ndarray, ids: range) -> list[dict]:
    clusters = []
    for c in ids:
        members = np.flatnonzero(labels == c)
        clusters.append(
            {
                "id": c,
                "members": [
                    {
                        "proposal": int(i),
                        "frame": int(table.frame[i]),
                        "name": str(table.name[i]),
                        "box_xyxy_px": [round(float(v), 2) for v in table.boxes_xyxy_px[i]],
                    }
                    for i in members
                ],
            }
        )
    return clusters


def cluster_montage(seq, table: ProposalTable, labels: np.ndarray, cfg) -> bytes | None:
    """PNG bytes: a row of up to ``montage_crops`` crops for each of the largest clusters."""
    import cv2

    from perception.crops import crop_bank

    count = min(cfg.montage_clusters, int(labels.max() + 1) if len(labels) else 0)
    if count == 0:
        return None
    rng = np.random.default_rng(cfg.seed)
    rows = []
    for c in range(count):
        members = np.flatnonzero(labels == c)
        rows.append(np.sort(rng.choice(members, min(cfg.montage_crops, len(members)), False)))
    wanted = np.concatenate(rows)
    groups = [wanted[table.frame[wanted] == f] for f in np.unique(table.frame[wanted])]
    reads = seq.frames(int(table.frame[g[0]]) for g in groups)
    frames = ((frame, g, table.boxes_xyxy_px[g]) for frame, g in zip(reads, groups))
    side = 64
    bank = crop_bank(frames, len(table), size=side, jitter=0)
    canvas = np.full((count * (side + 4), cfg.montage_crops * (side + 4) + 40, 3), 255, np.uint8)
    for r, ids in enumerate(rows):
        y = r * (side + 4) + 2
        cv2.putText(canvas, str(r), (2, y + side // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 0, 1)
        for k, i in enumerate(ids):
            x = 40 + k * (side + 4)
            canvas[y : y + side, x : x + side] = bank.rgb[i]
    ok, png = cv2.imencode(".png", canvas[:, :, ::-1])
    return png.tobytes() if ok else None


def pr_curve(sweep: list[dict], chosen: float) -> bytes:
    """PNG bytes: discovery precision against recall, each point labelled by its bandwidth."""
    fig, ax = pyplot().subplots(figsize=(5, 4), dpi=100)
    points = [s for s in sweep if s["precision"] is not None]
    ax.plot([s["recall"] for s in points], [s["precision"] for s in points], "o-", color="C0")
    for s in points:
        style = {"weight": "bold"} if s["bandwidth"] == chosen else {}
        ax.annotate(f"{s['bandwidth']:g}", (s["recall"], s["precision"]), fontsize=8, **style)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title("discovery over bandwidths")
    fig.tight_layout()
    return png_bytes(fig)


def tsne_plot(vectors: np.ndarray, instance: np.ndarray, cfg) -> bytes:
    """PNG bytes: a 2-D t-SNE of (a sample of) the embeddings, coloured by instance, background
    grey."""
    from sklearn.manifold import TSNE

    rng = np.random.default_rng(cfg.seed)
    pick = np.arange(len(vectors))
    if len(pick) > cfg.tsne_points:
        pick = np.sort(rng.choice(pick, cfg.tsne_points, replace=False))
    fig, ax = pyplot().subplots(figsize=(6, 6), dpi=100)
    if len(pick) >= 5:
        perplexity = min(30.0, (len(pick) - 1) / 3)
        xy = TSNE(2, perplexity=perplexity, random_state=cfg.seed, init="pca").fit_transform(
            vectors[pick]
        )
        inst = instance[pick]
        bg = inst <= 0
        ax.scatter(xy[bg, 0], xy[bg, 1], s=3, color="0.8", label="background")
        ax.scatter(xy[~bg, 0], xy[~bg, 1], s=6, c=inst[~bg] % 20, cmap="tab20")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_title("embeddings (t-SNE), coloured by instance")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    return png_bytes(fig)
