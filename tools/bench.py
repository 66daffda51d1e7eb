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
from tools.config import SsodConfig
from tools.synth.noise import ColourNoise, DepthNoise
from tools.synth.world import build_world, camera_model, generate_world

TARGETS = {
    "render_fps_1core": (">=", 10.0),
    "read_fps_avd": (">=", 100.0),
    "read_fps_tum": (">=", 100.0),
    "read_peak_growth": ("<=", 1.10),
}


def bench_world_config(config: SsodConfig, seed: int):
    """The synth config of one benchmark world: one scan, a robot tour of ``bench.frames``."""
    synth = config.synth.model_dump()
    synth.update(seed=seed, scans=1, captures=["trajectory"])
    synth["trajectory"]["frames"] = config.bench.frames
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
        row["render_fps_1core"] = render_fps_one_core(cfg, config.bench.frames)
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
