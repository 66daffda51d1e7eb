"""``ssod bench``: a fixed suite of benchmark worlds, what each stage costs and achieves.

The worlds' seeds are the config's ``bench.seeds``, never ones used for tuning. This first form
measures rendering and reading; later stages add their rows. Results go to ``bench.out`` as
JSON (written atomically) with each figure's target and whether it was met.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from mapping import imageio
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
}
RENDER_FRAMES = 120  # frames timed for the rendering figure


def bench_world_config(config: SsodConfig, seed: int):
    """The synth config of one benchmark world: one scan, a robot tour of ``bench.frames``."""
    synth = config.synth.model_dump()
    synth.update(seed=seed, scans=1, captures=["trajectory", "grid"])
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
            row.update(mapping_rows(open_sequence(scene), config, Path(tmp) / "run"))
            if progress:
                progress(f"world {seed}: grid scan poses")
            row.update(grid_rows(open_sequence(Path(tmp) / "world" / "grid_1"), config))
        worlds.append(row)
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
    return results


def _summary(worlds: list[dict]) -> dict:
    """Per target: the worst value over the worlds and whether it meets the target."""
    out = {}
    for key, (op, target) in TARGETS.items():
        values = [w[key] for w in worlds]
        worst = min(values) if op == ">=" else max(values)
        met = worst >= target if op == ">=" else worst <= target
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


def grid_rows(seq, config: SsodConfig) -> dict:
    """ATE of the grid-scan poses (move pointers, nominal moves as guesses) against the extent."""
    from mapping.slam import estimate_poses
    from tools.mapping_stage import graph_settings, odometry_policy

    started = time.perf_counter()
    graph, _ = graph_settings(config.mapping)
    est = estimate_poses(seq, "estimate", odometry_policy(config.mapping), graph)
    elapsed = time.perf_counter() - started
    gt = [seq.pose(i) for i in range(len(seq))]
    m = evaluate(seq.timestamps, est.poses, seq.timestamps, gt)
    return {
        "grid_ate_m": m.ate_rmse_m,
        "grid_extent_m": m.extent_m,
        "grid_ate_pct_extent": 100 * m.ate_rmse_m / m.extent_m,
        "grid_poses_fps": len(seq) / elapsed,
    }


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
