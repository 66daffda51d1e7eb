"""``ssod synth``: a whole synthetic world — one house, two scans with objects moved — on disk.

The world folder is a dataset root as AVD's: scene folders (``trajectory_1``, ``grid_1``,
``trajectory_2``, ``grid_2``, as configured) beside ``instance_id_map.txt``, plus
``instance_categories.txt`` and ``world.json`` (the layout and every object's placement per scan:
the 3D ground truth). It is written under a temporary name and renamed when complete, so an
interrupted run leaves no half world under the final name.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping import imageio
from mapping.annotations import INSTANCE_BOXES
from mapping.camera import CameraModel
from mapping.frame import Intrinsics
from mapping.geometry import min_box_size_px
from tools.config import SynthConfig
from tools.synth.capture import Capture, FloorMap, grid_scan, trajectory
from tools.synth.house import WALL_H, House, build_house
from tools.synth.noise import ColourNoise, DepthNoise
from tools.synth.objects import (
    SHAPES,
    ObjectInstance,
    Placement,
    make_instances,
    object_parts,
    place_objects,
)
from tools.synth.render import Renderer, visible_boxes
from tools.synth.scene import Atlas
from tools.synth.writer import SceneWriter, difficulty, image_name

# Independent random streams, so changing one part of a world leaves the others as they were.
STREAM_HOUSE, STREAM_INSTANCES, STREAM_PLACE, STREAM_CAPTURE, STREAM_NOISE = range(5)


def rng_for(seed: int, stream: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, stream, *more])


@dataclass
class SceneSummary:
    name: str
    kind: str
    scan: int
    frames: int
    boxes: int
    instances_seen: int
    render_s: float


@dataclass
class WorldSummary:
    path: Path
    seed: int
    rooms: int
    instances: list[ObjectInstance]
    scenes: list[SceneSummary] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.scenes)


def camera_model(cfg: SynthConfig) -> CameraModel:
    c = cfg.camera
    cx = (c.width - 1) / 2 if c.cx is None else c.cx
    cy = (c.height - 1) / 2 if c.cy is None else c.cy
    return CameraModel(
        Intrinsics(c.width, c.height, c.fx, c.fy, cx, cy), c.model, tuple(c.distortion)
    )


@dataclass
class World:
    """The house and its objects, before anything is rendered."""

    cfg: SynthConfig
    atlas: Atlas
    house: House
    instances: list[ObjectInstance]
    floor: FloorMap
    placements: dict[int, dict[int, Placement]]  # scan -> instance id -> placement

    def renderer(self, scan: int) -> Renderer:
        parts = list(self.house.parts)
        for inst in self.instances:
            parts += object_parts(inst, self.placements[scan][inst.instance_id])
        lights = [(*r.center, WALL_H - 0.15) for r in self.house.rooms]
        return Renderer(parts, self.atlas, np.array(lights), self.cfg.render_threads, self.cfg.seed)

    def capture(self, scan: int, kind: str) -> Capture:
        cfg = self.cfg
        rng = rng_for(cfg.seed, STREAM_CAPTURE, scan, 0 if kind == "grid" else 1)
        # The tour bobs 3 cm about its height: keep it inside the configured range.
        lo, hi = cfg.camera_height_min_m, cfg.camera_height_max_m
        margin = min(0.03, (hi - lo) / 2) if kind == "trajectory" else 0.0
        height = rng.uniform(lo + margin, hi - margin)
        if kind == "grid":
            g = cfg.grid
            spacing = (g.spacing_min_m, g.spacing_max_m)
            return grid_scan(
                rng, self.house, self.floor, g.frames, spacing, g.headings, height, g.pitch_deg
            )
        t = cfg.trajectory
        return trajectory(
            rng,
            self.house,
            self.floor,
            t.frames,
            t.rate_hz,
            height,
            t.pitch_deg,
            t.max_speed_mps,
            t.turn_rate_deg_s,
        )


def build_world(cfg: SynthConfig) -> World:
    """The house, its instances and their placements in every scan, from ``cfg.seed``."""
    atlas = Atlas()
    house = build_house(rng_for(cfg.seed, STREAM_HOUSE), atlas, cfg.rooms_min, cfg.rooms_max)
    instances = make_instances(
        rng_for(cfg.seed, STREAM_INSTANCES), atlas, cfg.instances, cfg.alike_pairs
    )
    placements = {1: place_objects(rng_for(cfg.seed, STREAM_PLACE, 1), instances, house.supports)}
    if cfg.scans > 1:
        rng = rng_for(cfg.seed, STREAM_PLACE, 2)
        stay = rng.random(len(instances)) >= cfg.moved_fraction
        keep = {i.instance_id: placements[1][i.instance_id] for i, s in zip(instances, stay) if s}
        placements[2] = place_objects(rng, instances, house.supports, keep)
    return World(cfg, atlas, house, instances, FloorMap(house), placements)


def generate_world(
    out: Path,
    cfg: SynthConfig,
    progress: Callable[[str, int, int], None] | None = None,
    workers: int | None = None,
) -> WorldSummary:
    """Render and write the world of ``cfg`` into ``out`` (which must not exist or be empty).

    The scans render in ``workers`` processes (default: one per scan, at most one per core);
    each scan's scenes are rendered in order by one process, so the files are the same bytes
    whatever the number of workers."""
    with imageio.folder_written_whole(Path(out), "--out or remove it") as partial:
        world = build_world(cfg)
        summary = WorldSummary(Path(out), cfg.seed, len(world.house.rooms), world.instances)
        scans = list(range(1, cfg.scans + 1))
        if workers is None:
            workers = min(len(scans), os.cpu_count() or 1)
        # Forked workers inherit the built world; where there is no fork, one process renders.
        if workers > 1 and len(scans) > 1 and "fork" in multiprocessing.get_all_start_methods():
            by_scan = _render_scans_in_parallel(world, partial, scans, workers, progress)
        else:
            by_scan = [_render_scan(world, partial, scan, progress) for scan in scans]
        summary.scenes.extend(scene for scenes in by_scan for scene in scenes)
        _write_world_files(partial, world, summary)
    return summary


def _render_scan(
    world: World, partial: Path, scan: int, progress, threads: int | None = None
) -> list[SceneSummary]:
    """Every capture of one scan, in the configured order, by one renderer (ray casting on
    ``threads`` threads, default the config's)."""
    renderer, camera, scenes = world.renderer(scan), camera_model(world.cfg), []
    if threads is not None:
        renderer.nthreads = threads
    for kind in world.cfg.captures:
        name = f"{kind}_{scan}"
        capture = world.capture(scan, kind)
        started = time.perf_counter()
        scene = _render_scene(partial / name, world, renderer, camera, capture, scan, progress)
        scenes.append(SceneSummary(name, kind, scan, *scene, time.perf_counter() - started))
    return scenes


# The world a forked rendering process inherits, and the queue its progress goes back by.
_FORKED: dict = {}
_DONE = "done"


def _ignore_interrupts() -> None:
    # Ctrl-C reaches the whole process group: the parent alone handles it (in one line) and
    # stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _render_forked(scan: int) -> list[SceneSummary]:
    queue, world = _FORKED["queue"], _FORKED["world"]
    try:
        return _render_scan(world, _FORKED["partial"], scan,
                            lambda name, done, total: queue.put((name, done, total)),
                            threads=_FORKED["threads"])  # fmt: skip
    finally:
        queue.put((_DONE, scan, 0))


def _render_scans_in_parallel(world: World, partial: Path, scans: list[int], workers: int,
                              progress) -> list[list[SceneSummary]]:  # fmt: skip
    """``_render_scan`` of each scan in forked processes (the cores shared among them);
    progress relayed from them until each has said it is done; a worker's error, or its
    death, is raised here."""
    import queue as queues
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("fork")  # the world is inherited, not pickled
    channel = context.Queue()
    threads = world.cfg.render_threads or max(1, (os.cpu_count() or 1) // workers)
    _FORKED.update(world=world, partial=partial, queue=channel, threads=threads)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_ignore_interrupts)
    try:
        futures = [pool.submit(_render_forked, scan) for scan in scans]
        finished = 0
        while finished < len(scans):
            try:
                name, done, total = channel.get(timeout=0.5)
            except queues.Empty:
                # A worker that failed or died sends nothing more: its future says so.
                failed = [f for f in futures if f.done() and f.exception() is not None]
                if failed:
                    raise failed[0].exception() from None
                continue
            if name == _DONE:
                finished += 1
            elif progress:
                progress(name, done, total)
        return [f.result() for f in futures]
    except BaseException:
        _stop_workers(pool)  # the other scans are of no use now: don't wait for them
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        _FORKED.clear()


def _stop_workers(pool) -> None:
    if hasattr(pool, "terminate_workers"):  # Python 3.14
        pool.terminate_workers()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()


def _render_scene(folder, world: World, renderer, camera, capture: Capture, scan, progress):
    cfg = world.cfg
    depth_noise = DepthNoise(**cfg.depth_noise.model_dump())
    colour_noise = ColourNoise(**cfg.colour_noise.model_dump())
    rng = rng_for(cfg.seed, STREAM_NOISE, scan, 0 if capture.kind == "grid" else 1)
    writer = SceneWriter(folder, camera, cfg.jpeg_quality, timestamp0_s=1.7e9 + 1000.0 * scan)
    min_w, min_h = min_box_size_px(camera.intrinsics.width, camera.intrinsics.height)
    phase = rng.uniform(0, 2 * np.pi)
    boxes_total, seen = 0, set()
    for i, (t, T) in enumerate(zip(capture.timestamps_s, capture.T_world_cam)):
        view = renderer.render(T, camera, colour_noise.exposure(float(t), phase))
        rgb = colour_noise.apply(rng, view.rgb)
        depth = depth_noise.apply(rng, view.depth_m, view.cos_incidence)
        boxes = []
        for iid, (x0, y0, x1, y1, count) in visible_boxes(
            view.instance, cfg.min_visible_px
        ).items():
            vis = min(1.0, count / max(view.footprint_px.get(iid, count), 1))
            small = (x1 + 1 - x0) < min_w or (y1 + 1 - y0) < min_h
            boxes.append([x0, y0, x1, y1, iid, difficulty(vis, small), vis])
            seen.add(iid)
        writer.add(
            image_name(cfg.seed, scan, capture.kind, i),
            float(t),
            T,
            rgb,
            depth,
            view.instance,
            boxes,
        )
        boxes_total += len(boxes)
        if progress:
            progress(folder.name, i + 1, len(capture.timestamps_s))
    writer.finish(capture.moves)
    return len(capture.timestamps_s), boxes_total, len(seen)


def _write_world_files(root: Path, world: World, summary: WorldSummary) -> None:
    lines = [f"{i.name} {i.instance_id}" for i in world.instances]
    imageio.atomic_write_text(root / "instance_id_map.txt", "\n".join(lines) + "\n")
    lines = [f"{i.name} {i.category}" for i in world.instances]
    imageio.atomic_write_text(root / "instance_categories.txt", "\n".join(lines) + "\n")
    house = world.house
    record = {
        "seed": world.cfg.seed,
        "rooms": [[r.x0, r.y0, r.x1, r.y1] for r in house.rooms],
        "doors": [list(d) for d in house.doors],
        "instances": [
            {"id": i.instance_id, "name": i.name, "category": i.category, "alike_of": i.alike_of}
            for i in world.instances
        ],
        "placements": {
            str(scan): {
                str(iid): {"xyz_m": [p.x, p.y, p.z], "yaw_rad": p.yaw_rad}
                for iid, p in placed.items()
            }
            for scan, placed in world.placements.items()
        },
        # Timings stay out: the same seed must give the same bytes.
        "scenes": [
            {k: v for k, v in s.__dict__.items() if k != "render_s"} for s in summary.scenes
        ],
        "config": world.cfg.model_dump(mode="json"),
    }
    imageio.atomic_write_text(root / "world.json", json.dumps(record, indent=1, default=float))
    for scene in summary.scenes:
        boxes = instance_boxes(world.instances, world.placements[scene.scan])
        imageio.atomic_write_text(root / scene.name / INSTANCE_BOXES, json.dumps(boxes, indent=1))


def instance_boxes(instances, placed: dict[int, Placement]) -> dict:
    """``instance_boxes.json``'s document: each instance's 3D box where ``placed`` stands it."""
    out = {}
    for inst in instances:
        p = placed[inst.instance_id]
        parts, _ = SHAPES[inst.category]
        size = [max(s[0] for _, s, _, _ in parts), max(s[1] for _, s, _, _ in parts)]
        out[str(inst.instance_id)] = {
            "centre_m": [p.x, p.y, p.z + inst.height_m / 2],
            "size_m": [*size, inst.height_m],
            "yaw_rad": p.yaw_rad,
        }
    return {"frame": "world", "instances": out}


def load_summary(out: Path, cfg: SynthConfig) -> WorldSummary | None:
    """The summary of the complete world in ``out`` if ``cfg`` made it, else None."""
    record_path = Path(out) / "world.json"
    if not record_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if record.get("config") != cfg.model_dump(mode="json"):
        return None
    instances = [
        ObjectInstance(i["id"], i["name"], i["category"], -1, -1, -1, i["alike_of"])
        for i in record["instances"]
    ]
    scenes = [SceneSummary(**s, render_s=0.0) for s in record["scenes"]]
    return WorldSummary(Path(out), record["seed"], len(record["rooms"]), instances, scenes)
