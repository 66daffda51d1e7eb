"""``ssod bench``: a fixed suite of benchmark worlds, what each stage costs and achieves.

The worlds' seeds are the config's ``bench.seeds``, never ones used for tuning. The suite
measures rendering, reading, mapping, proposals, association and the embedding; figures of a
capture kind carry it after a dot (``proposals_recall_iou50.grid``), ``.gt`` marks the ground-
truth proposals beside the default geometric ones. Results go to ``bench.out`` as
JSON (written atomically) with each figure's target and whether it was met.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from mapping import imageio
from mapping.errors import InputError
from mapping.readers import open_sequence
from mapping.trajectory import evaluate
from tools.config import SsodConfig
from tools.synth.noise import ColourNoise, DepthNoise
from tools.synth.world import build_world, camera_model, generate_world

TARGETS = {
    "render_fps_1core": (">=", 10.0),
    "read_fps_avd": (">=", 100.0),
    "read_fps_tum": (">=", 100.0),
    "read_peak_growth": ("<=", 1.10),
    "map_ate_pct_path": ("<=", 1.0),
    "map_vs_best_baseline": ("<=", 0.5),
    "map_odometry_fps": (">=", 30.0),
    "map_tsdf_fps": (">=", 20.0),
    "map_fps": (">=", 10.0),
    "grid_ate_pct_extent": ("<=", 2.0),
    "proposals_recall_iou50": (">=", 0.70),
    "proposals_per_frame_max": ("<=", 100),
    "proposals_fps": (">=", 20.0),
    "association_gt_precision": (">=", 0.95),
    "association_gt_recall": (">=", 0.70),
    "association_precision_gain_vs_paper": (">", 0.0),
    "association_f1_gap_estimated": ("<=", 0.05),
    "association_frame_pairs_per_s_50": (">=", 100.0),
    "embedding_retrieval_r1": (">=", 0.60),
    "embedding_r1_vs_untrained": (">=", 2.0),
    "embedding_train_seconds_2000": ("<=", 300.0),
    "discovery_precision": (">=", 0.95),
    "discovery_recall": (">=", 0.75),
    "ssod_dist_map50_k1": (">=", 0.25),
    "ssod_dist_map50_k5": (">=", 0.35),
    "ssod_dist_k1_vs_supervised": (">=", 2.0),
    "ssod_dist_rises_with_k": (">=", 0.0),
    "ssod_cluster_map50": (">=", 0.45),
    "ssod_cluster_minus_dist_k5": (">=", 0.0),
    "moved_precision": (">=", 1.0),
    "moved_recall": (">=", 1.0),
    "objects_found_share": (">=", 1.0),
    "objects_centroid_err_m_median_gt": ("<=", 0.05),
    "objects_centroid_err_m_median_est": ("<=", 0.10),
    "meanshift_20k_seconds": ("<=", 60.0),
}
KINDS = ("trajectory", "grid")
PAPER_SWEEP = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)  # IoU thresholds the paper's rule is run at
RENDER_FRAMES = 120  # frames timed for the rendering figure


def bench_world_config(config: SsodConfig, seed: int):
    """The synth config of one benchmark world: two scans, each a robot tour and a grid scan
    of ``bench.frames``."""
    synth = config.synth.model_dump()
    synth.update(seed=seed, scans=2, captures=["trajectory", "grid"])
    synth["trajectory"]["frames"] = config.bench.frames
    synth["grid"]["frames"] = config.bench.frames
    synth["camera"].update(width=640, height=480)
    return type(config.synth).model_validate(synth)


def render_fps_one_core(cfg, frames: int) -> float:
    """Frames/s of rendering plus the sensor models, ray casting pinned to one thread."""
    world = build_world(cfg)
    renderer = world.renderer(1)
    renderer.nthreads = 1
    capture = world.capture(1, "trajectory")
    camera = camera_model(cfg)
    depth_noise = DepthNoise(**cfg.depth_noise.model_dump())
    colour_noise = ColourNoise(**cfg.colour_noise.model_dump())
    rng = np.random.default_rng(0)
    renderer.render(capture.T_world_cam[0], camera)  # ray tables are built on first use
    poses = capture.T_world_cam[:frames]
    started = time.perf_counter()
    for T in poses:
        view = renderer.render(T, camera)
        colour_noise.apply(rng, view.rgb)
        depth_noise.apply(rng, view.depth_m, view.cos_incidence)
    return len(poses) / (time.perf_counter() - started)


def read_fps(folder: Path, fmt: str) -> tuple[float, float, float]:
    """Frames/s reading every frame, and tracemalloc peaks (MB) over the first half and all."""
    seq = open_sequence(folder, fmt)
    half = len(seq) // 2
    tracemalloc.start()
    started = time.perf_counter()
    peak_half = 0.0
    for i, frame in enumerate(seq):
        del frame
        if i + 1 == half:
            peak_half = tracemalloc.get_traced_memory()[1] / 1e6
    elapsed = time.perf_counter() - started
    peak_full = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return len(seq) / elapsed, peak_half, peak_full


def run_bench(config: SsodConfig, progress=None) -> dict:
    """Run the suite; returns (and writes to ``config.bench.out``) the results."""
    worlds = []
    for seed in config.bench.seeds:
        cfg = bench_world_config(config, seed)
        if progress:
            progress(f"world {seed}: rendering on one core")
        row = {"seed": seed, "frames": config.bench.frames}
        row["render_fps_1core"] = render_fps_one_core(cfg, min(RENDER_FRAMES, config.bench.frames))
        with tempfile.TemporaryDirectory(prefix="ssod-bench-") as tmp:
            if progress:
                progress(f"world {seed}: writing")
            started = time.perf_counter()
            summary = generate_world(Path(tmp) / "world", cfg)
            row["generate_fps_all_cores"] = summary.frames / (time.perf_counter() - started)
            scene = Path(tmp) / "world" / "trajectory_1"
            for fmt in ("avd", "tum"):
                if progress:
                    progress(f"world {seed}: reading as {fmt}")
                fps, peak_half, peak_full = read_fps(scene, fmt)
                row[f"read_fps_{fmt}"] = fps
                row[f"read_peak_mb_half_{fmt}"] = peak_half
                row[f"read_peak_mb_full_{fmt}"] = peak_full
            row["read_peak_growth"] = max(
                row[f"read_peak_mb_full_{f}"] / max(row[f"read_peak_mb_half_{f}"], 1e-9)
                for f in ("avd", "tum")
            )
            if progress:
                progress(f"world {seed}: mapping and its baselines")
            runs = Path(tmp) / "runs"
            row.update(mapping_rows(open_sequence(scene), config, runs / "trajectory_1"))
            if progress:
                progress(f"world {seed}: grid scan poses")
            grid = open_sequence(Path(tmp) / "world" / "grid_1")
            row.update(grid_rows(grid, config, runs / "grid_1"))
            for kind in KINDS:
                row.update(perception_rows(Path(tmp) / "world", runs, kind, config, progress, seed))
        worlds.append(row)
    if progress:
        progress("mean-shift on 20,000 embeddings")
    timing = {"meanshift_20k_seconds": meanshift_seconds()}
    worlds.append({"seed": "all", **timing})
    results = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
        },
        "worlds": worlds,
        "summary": _summary(worlds),
    }
    out = Path(config.bench.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.atomic_write_text(out, json.dumps(results, indent=2))
    imageio.atomic_write_text(out.with_name(RESULTS_MD), results_markdown(results))
    return results


RESULTS_MD = "RESULTS.md"
# The tables of RESULTS.md, in the paper's order, each the figures whose names start so.
SECTIONS = (
    ("Mapping (poses and the fused map)", ("map_", "grid_", "baseline_")),
    ("Proposals and association (the paper's Table 2)", ("proposals_", "association_")),
    ("The embedding", ("embedding_",)),
    ("Discovery (the paper's Table 3)", ("discovery_", "objects_discovery")),
    (
        "Few-shot detection, mAP@0.5 (the paper's Tables 4-5)",
        ("ssod_", "supervised_", "untrained_"),
    ),
    ("The object map and what moved", ("objects_", "moved_")),
    ("Rendering, reading and mean-shift", ("render_", "generate_", "read_", "meanshift_")),
)


def results_markdown(results: dict) -> str:
    """``RESULTS.md``: the results' scalar figures as tables by stage, one column per world,
    each with its target and whether every world met it."""
    worlds = results["worlds"]
    lines = [
        "# ssod benchmark results",
        "",
        "Synthetic houses generated from the seeds below (never tuned on), not the Active Vision",
        "Dataset: the figures are laid out like the paper's tables, but the data differ, so they",
        "are not the paper's numbers. Written by `ssod bench` with `results.json` beside it.",
        "",
        f"Machine: {results.get('machine', {})}",
    ]
    head = ["figure", *[_column(w["seed"]) for w in worlds], "target", "met"]
    scalar, shown = _scalar_keys(worlds), set()
    for title, prefixes in SECTIONS:
        keys = [k for k in scalar if k.startswith(prefixes) and k not in shown]
        if not keys:
            continue
        shown.update(keys)
        lines += ["", f"## {title}", "", "| " + " | ".join(head) + " |",
                  "|" + " --- |" * len(head)]  # fmt: skip
        for key in keys:
            rule = TARGETS.get(key.split(".")[0])
            verdicts = [target_met(key, w.get(key)) for w in worlds]
            verdicts = [v for v in verdicts if v is not None]
            met = all(verdicts) if verdicts else None
            cells = [_cell(w.get(key)) for w in worlds]
            target = f"{rule[0]} {rule[1]}" if rule else ""
            verdict = "" if met is None else ("yes" if met else "**no**")
            lines.append("| " + " | ".join([f"`{key}`", *cells, target, verdict]) + " |")
    return "\n".join(lines) + "\n"


def _column(seed) -> str:
    return "all worlds" if seed == "all" else f"world {seed}"


def _scalar_keys(worlds: list[dict]) -> list[str]:
    """Every world's figure names in first-seen order, the sweeps and curves left out."""
    keys = dict.fromkeys(
        k for w in worlds for k, v in w.items() if k != "seed" and not isinstance(v, (list, dict))
    )
    return list(keys)


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def target_met(key: str, value) -> bool | None:
    """Whether ``value`` of figure ``key`` (``base.kind...``) meets its target (None: none)."""
    rule = TARGETS.get(key.split(".")[0])
    if rule is None or not isinstance(value, (int, float)):
        return None
    op, target = rule
    return bool({">=": value >= target, ">": value > target, "<=": value <= target}[op])


def _summary(worlds: list[dict]) -> dict:
    """Per target: the worst value over the worlds (and capture kinds, for the perception
    figures, which come per kind as ``<key>.<kind>``) and whether it meets the target. The
    targets hold for the default proposals; the ``.gt`` figures are reported beside them."""
    out = {}
    for key, (op, target) in TARGETS.items():
        values = [
            w[k]
            for w in worlds
            for k in w
            if (k == key or k.startswith(key + ".")) and not k.endswith(".gt")
        ]
        values = [v for v in values if v is not None]
        if not values:
            out[key] = {"worst": None, "target": f"{op} {target}", "met": False}
            continue
        worst = min(values) if op in (">=", ">") else max(values)
        met = {">=": worst >= target, ">": worst > target, "<=": worst <= target}[op]
        out[key] = {"worst": worst, "target": f"{op} {target}", "met": bool(met)}
    return out


def mapping_rows(seq, config: SsodConfig, out: Path) -> dict:
    """ATE of the mapping stage and of the baselines on one tour, and the stage's speeds."""
    from tools.mapping_stage import run

    outcome = run(seq, out, config)
    m = outcome.metrics["mapping"]
    gt = [seq.pose(i) for i in range(len(seq))]
    row = {
        "map_ate_m": m["ate_rmse_m"],
        "map_ate_pct_path": m["ate_pct_path"],
        "map_path_m": m["path_length_m"],
        "map_loops": m["loops_accepted"],
        "map_odometry_fps": m["odometry_fps"],
        "map_poses_fps": m["poses_fps"],
        "map_tsdf_fps": m["tsdf_fps"],
        "map_fps": m["fps"],
    }
    baselines = {
        "kiss_default": _kiss_in_subprocess(seq.path, tuned=False),
        "kiss_tuned": _kiss_in_subprocess(seq.path, tuned=True),
        "rgbd_alone": rgbd_alone(seq, config.mapping.odometry.width),
    }
    for name, poses in baselines.items():
        ate = (
            None
            if poses is None
            else evaluate(seq.timestamps, poses, seq.timestamps, gt).ate_rmse_m
        )
        row[f"baseline_{name}_ate_pct_path"] = (
            None if ate is None else 100 * ate / m["path_length_m"]
        )
    best = min(
        (v for k, v in row.items() if k.startswith("baseline_") and v is not None), default=None
    )
    row["map_vs_best_baseline"] = None if best is None else m["ate_pct_path"] / best
    return row


def grid_rows(seq, config: SsodConfig, out: Path) -> dict:
    """ATE of the grid-scan poses (move pointers, nominal moves as guesses) against the extent;
    the mapping stage's run folder is kept for the perception rows."""
    from tools.mapping_stage import run

    m = run(seq, out, config).metrics["mapping"]
    return {
        "grid_ate_m": m["ate_rmse_m"],
        "grid_extent_m": m["extent_m"],
        "grid_ate_pct_extent": m["ate_pct_extent"],
        "grid_poses_fps": m["poses_fps"],
    }


def perception_rows(world: Path, runs: Path, kind: str, config: SsodConfig, progress, seed):
    """Proposals, association and embedding of one capture kind, geometric and gt proposals.

    Scan 1's run folder holds the mapping stage's estimated poses: association is scored with
    them and with the ground truth; the embedder trains on the pairs from estimated poses (what
    a user without poses gets) and scan 2 is the retrieval's query against scan 1.
    """
    import shutil

    from tools import perception_stage as stage
    from tools.config import with_overrides
    from tools.runs import start_run

    row = {}
    for source in ("geometric", "gt"):
        cfg = with_overrides(config, "perception.proposals", source=source)
        tag = f"{kind}.{source}" if source != "geometric" else kind
        scan1, scan2 = runs / f"{kind}_1_{source}", runs / f"{kind}_2_{source}"
        shutil.copytree(runs / f"{kind}_1", scan1)
        start_run(scan2, world / f"{kind}_2")
        if progress:
            progress(f"world {seed}: {kind} perception, {source} proposals")
        p = stage.propose(scan1, cfg)
        stage.propose(scan2, cfg)
        row[f"proposals_recall_iou50.{tag}"] = p["recall_iou50"]
        row[f"proposals_per_frame_mean.{tag}"] = p["per_frame_mean"]
        row[f"proposals_per_frame_max.{tag}"] = p["per_frame_max"]
        if source == "geometric":
            row[f"proposals_fps.{tag}"] = p["fps"]
        row.update(association_rows(scan1, cfg, tag))
        if source == "gt" and not config.bench.embedding_gt:
            continue  # the embedder on annotated boxes is an optional reference
        try:
            t = stage.train(scan1, cfg)
        except InputError as err:  # a capture too short to associate anything
            row[f"embedding_skipped.{tag}"] = str(err)
            continue
        e = stage.embed(scan2, cfg, model_path=scan1 / stage.EMBEDDER, gallery=scan1)
        row[f"embedding_retrieval_r1.{tag}"] = e["retrieval_r1"]
        row[f"embedding_retrieval_r1_untrained.{tag}"] = e["retrieval_r1_untrained"]
        r1, r0 = e["retrieval_r1"], e["retrieval_r1_untrained"]
        row[f"embedding_r1_vs_untrained.{tag}"] = r1 / r0 if r1 is not None and r0 else None
        row[f"embedding_queries.{tag}"] = e.get("queries")
        row[f"embedding_queries_all.{tag}"] = e.get("queries_all")
        row[f"embedding_retrieval_r1_all_queries.{tag}"] = e["retrieval_r1_all_queries"]
        row[f"embedding_retrieval_r1_untrained_all_queries.{tag}"] = e[
            "retrieval_r1_untrained_all_queries"
        ]
        row[f"embedding_loss_first_last_100.{tag}"] = [t["loss_first_100"], t["loss_last_100"]]
        row[f"embedding_steps_per_s.{tag}"] = t["steps_per_s"]
        row[f"embedding_pairs.{tag}"] = t["pairs"]
        row[f"embedding_pairs_associated.{tag}"] = t["pairs_associated"]
        if t["steps"] == 2000:
            row[f"embedding_train_seconds_2000.{tag}"] = t["train_seconds"]
        if source == "geometric":
            if progress:
                progress(f"world {seed}: {kind} discovery, few-shot detection, objects")
            row.update(discovery_rows(scan1, scan2, cfg, kind))
    return row


def discovery_rows(scan1: Path, scan2: Path, config: SsodConfig, kind: str) -> dict:
    """Discovery on scan 1, few-shot detection from scan 1 to scan 2, the object maps of both
    (scan 1 with its estimated and with ground-truth poses) and what moved between them."""
    import shutil

    from tools import perception_stage as stage
    from tools.config import with_overrides
    from tools.discovery_stage import discover
    from tools.fewshot_stage import fewshot
    from tools.objects_stage import moved, object_map

    row = {}
    stage.embed(scan1, config)
    d = discover(scan1, config)
    row[f"discovery_precision.{kind}"] = d.get("precision")
    row[f"discovery_recall.{kind}"] = d.get("recall")
    row[f"discovery_clusters.{kind}"] = d["clusters"]
    row[f"discovery_instances.{kind}"] = d.get("instances")
    row[f"discovery_precision_all_instances.{kind}"] = d.get("precision_all_instances")
    row[f"discovery_recall_all_instances.{kind}"] = d.get("recall_all_instances")
    row[f"discovery_sweep.{kind}"] = [
        [s["bandwidth"], s["precision"], s["recall"]] for s in d.get("sweep", [])
    ]
    f = fewshot(scan1, scan2, config)
    dist, sup = f["ssod_dist"]["map50"], f["baseline"]["supervised"]["map50"]
    for k, v in dist.items():
        row[f"ssod_dist_map50_{k}.{kind}"] = v
        row[f"supervised_map50_{k}.{kind}"] = sup.get(k)
    for k, v in f["baseline"]["untrained"]["map50"].items():
        row[f"untrained_map50_{k}.{kind}"] = v
    if dist.get("k1") is not None and sup.get("k1"):
        row[f"ssod_dist_k1_vs_supervised.{kind}"] = dist["k1"] / sup["k1"]
    ks = sorted(dist, key=lambda k: int(k[1:]))
    row[f"ssod_dist_rises_with_k.{kind}"] = min(
        (dist[b] - dist[a] for a, b in zip(ks, ks[1:])), default=None
    )
    cluster = f["ssod_cluster"]
    row[f"ssod_cluster_map50.{kind}"] = cluster["map50"]
    row[f"ssod_cluster_labels_spent.{kind}"] = cluster["labels_spent"]
    if cluster["map50"] is not None and dist.get("k5") is not None:
        row[f"ssod_cluster_minus_dist_k5.{kind}"] = cluster["map50"] - dist["k5"]
    row[f"ssod_dist_per_category_k5.{kind}"] = f["ssod_dist"]["per_category"].get("k5")
    row[f"fewshot_seconds.{kind}"] = f["fewshot"]["seconds"]
    est = object_map(scan1, config)
    truth = scan1.with_name(scan1.name + "_gtposes")
    shutil.copytree(scan1, truth)
    gt_config = with_overrides(config, "objects", poses="gt")
    gt = object_map(truth, gt_config)
    row[f"objects_count.{kind}"] = gt["count"]
    row[f"objects_merged.{kind}"] = gt["merged"]
    if gt.get("instances_seen8"):
        row[f"objects_found_share.{kind}"] = gt["instances_found"] / gt["instances_seen8"]
    row[f"objects_centroid_err_m_median_gt.{kind}"] = gt.get("centroid_err_m_median")
    row[f"objects_centroid_err_m_median_est.{kind}"] = est.get("centroid_err_m_median")
    row[f"objects_discovery_after_merge.{kind}"] = gt.get("discovery_after_merge")
    discover(scan2, config)
    object_map(scan2, gt_config)
    m = moved(truth, scan2, config)
    row[f"moved_precision.{kind}"] = m.get("precision")
    row[f"moved_recall.{kind}"] = m.get("recall")
    row[f"moved_judged.{kind}"] = m.get("judged")
    return row


def meanshift_seconds(count: int = 20000, dim: int = 128, bandwidth: float = 0.6) -> float:
    """Seconds the chunked mean-shift takes on ``count`` unit vectors: blobs of a few hundred
    views (objects) in a diffuse crowd (background), as discovery meets them."""
    from discovery.meanshift import MeanShift

    rng = np.random.default_rng(0)
    centres = rng.normal(size=(60, dim))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    blobs = centres[rng.integers(0, 60, count // 2)] + rng.normal(0, 0.02, (count // 2, dim))
    crowd = rng.normal(size=(count - count // 2, dim))
    vectors = np.vstack([blobs, crowd]).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    started = time.perf_counter()
    MeanShift(bandwidth).fit(vectors)
    return time.perf_counter() - started


def association_rows(run: Path, config: SsodConfig, tag: str) -> dict:
    """The association stage's figures, the paper's rule at its threshold and over a sweep of
    thresholds (the precision the improved rule gains at equal or better recall), and the rate
    at about 50 proposals a frame."""
    from perception.association import AssociationRule
    from perception.table import PROPOSALS, ProposalTable
    from tools import perception_stage as stage
    from tools.runs import run_sequence

    a = stage.associate_run(run, config)
    gt, estimated = a["per_pose_source"]["gt"], a
    row = {
        f"association_gt_precision.{tag}": gt["precision"],
        f"association_gt_recall.{tag}": gt["recall"],
        f"association_gt_f1.{tag}": gt["f1"],
        f"association_estimated_f1.{tag}": estimated["f1"],
        f"association_estimated_precision.{tag}": estimated["precision"],
        f"association_estimated_recall.{tag}": estimated["recall"],
        f"association_estimated_pairs.{tag}": estimated["pairs"],
        f"association_f1_gap_estimated.{tag}": (
            None if gt["f1"] is None or estimated["f1"] is None else gt["f1"] - estimated["f1"]
        ),
        f"association_pairs.{tag}": gt["pairs"],
    }
    seq = run_sequence(run, config)
    table = ProposalTable.read(run / PROPOSALS, len(seq))
    views = stage.depth_views(
        seq, [seq.pose(i) for i in range(len(seq))], config.perception.association.depth_width
    )
    sweep = []
    for threshold in PAPER_SWEEP:
        rule = dataclasses.replace(AssociationRule.paper(), min_iou=threshold)
        scores = stage.associate_views(views, table, config.perception, rule).scores
        sweep.append((threshold, scores["precision"], scores["recall"]))
    paper = sweep[0]
    row[f"association_paper_gt_precision.{tag}"] = paper[1]
    row[f"association_paper_gt_recall.{tag}"] = paper[2]
    row[f"association_paper_sweep.{tag}"] = sweep
    # The paper's best precision at a recall no lower than the improved rule's.
    rivals = [p for _, p, r in sweep if p is not None and r is not None and r >= gt["recall"]]
    row[f"association_precision_gain_vs_paper.{tag}"] = (
        gt["precision"] - max(rivals) if rivals and gt["precision"] is not None else None
    )
    row[f"association_frame_pairs_per_s_50.{tag}"] = pairs_per_second_at(views, table, config)
    return row


def pairs_per_second_at(views, table, config: SsodConfig, per_frame: int = 50) -> float:
    """Frame pairs/s of the improved rule with ``per_frame`` random boxes in every frame."""
    from perception.association import associate
    from tools import perception_stage as stage

    rng = np.random.default_rng(0)
    w, h = views[0].intrinsics.width * views[0].scale, views[0].intrinsics.height * views[0].scale
    boxes = []
    for _ in views:
        xy = rng.uniform(0, [w * 0.8, h * 0.8], (per_frame, 2))
        wh = rng.uniform(w / 16, w / 4, (per_frame, 2))
        boxes.append(np.concatenate([xy, np.minimum(xy + wh, [w, h])], 1).astype(np.float32))
    first = np.arange(len(views)) * per_frame
    frame_pairs = stage.candidate_pairs(views, config.perception)
    started = time.perf_counter()
    associate(views, boxes, first, frame_pairs, stage.association_rule(config.perception))
    return len(frame_pairs) / (time.perf_counter() - started)


def rgbd_alone(seq, width: int) -> list[np.ndarray]:
    """Open3D hybrid RGB-D odometry chained frame to frame from a constant-velocity guess, at
    the width the mapping stage's odometry works at."""
    from mapping.odometry import RgbdOdometry

    odo = RgbdOdometry(width=width)
    poses, prev, velocity = [np.eye(4)], None, np.eye(4)
    for frame in seq:
        cur = odo.prepare(frame)
        if prev is not None:
            step = odo.register(cur, prev, velocity)
            velocity = velocity if step is None else step.T_target_source
            poses.append(poses[-1] @ velocity)
        prev = cur
    return poses


def kiss_alone(path: str, tuned: bool) -> list[np.ndarray]:
    """KISS-ICP alone on every frame's depth points (its defaults, or tuned for depth)."""
    from mapping.odometry import KissOdometry

    seq = open_sequence(path)
    kiss = KissOdometry(stride=4, tuned=tuned)
    poses, last = [], np.eye(4)
    for frame in seq:
        T = kiss.step(frame)
        last = last if T is None else T
        poses.append(last)
    return poses


def _kiss_in_subprocess(path, tuned: bool) -> list[np.ndarray] | None:
    """``kiss_alone`` in a child process: KISS-ICP aborts the process where its solver fails."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.npy"
        code = (
            "import numpy as np; from tools.bench import kiss_alone; "
            f"np.save({str(out)!r}, np.array(kiss_alone({str(path)!r}, {tuned})))"
        )
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=1800)
        if done.returncode != 0 or not out.exists():
            return None
        return list(np.load(out))
