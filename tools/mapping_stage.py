"""The mapping stage (``ssod map``): poses for every frame, the fused map, the trajectory's error.

A factory builds each component from the config and hands it plain keyword arguments; ``run``
is the shell that does the I/O. The run folder gets ``config.yaml``, ``trajectory.tum``,
``trajectory.kitti``, ``map.ply``, ``mesh.ply``, ``trajectory.png``, ``metrics.json`` and
``map_frame.json`` (where the map's frame lies in the ground-truth world, when there is one).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping import imageio
from mapping.camera import downscaled_rgbd
from mapping.errors import InputError
from mapping.odometry import KissOdometry, OdometryPolicy, RgbdOdometry
from mapping.sequence import Sequence
from mapping.slam import GraphSettings, LoopSettings, PoseEstimate, estimate_poses
from mapping.threads import open3d_threads
from mapping.trajectory import evaluate, plot_trajectories, write_kitti, write_tum
from mapping.tsdf import TsdfMap
from perception.frame_pool import pool_workers
from tools.config import MappingConfig, SsodConfig
from tools.runs import finite, start_run, write_config, write_metrics

Progress = Callable[[str, int, int], None]


def odometry_policy(cfg: MappingConfig) -> OdometryPolicy:
    o = cfg.odometry
    rgbd = RgbdOdometry(
        width=o.width,
        method=o.method,
        iterations=tuple(o.iterations),
        depth_max_m=o.depth_max_m,
        depth_diff_m=o.depth_diff_m,
    )
    kiss = (
        KissOdometry(stride=o.kiss_stride, voxel_size_m=o.kiss_voxel_m) if o.kiss_fallback else None
    )
    return OdometryPolicy(rgbd, kiss, good_fitness=o.good_fitness, min_fitness=o.min_fitness)


def graph_settings(cfg: MappingConfig) -> tuple[GraphSettings, LoopSettings]:
    g = cfg.graph
    graph = GraphSettings(
        keyframe_translation_m=g.keyframe_translation_m,
        keyframe_rotation_deg=g.keyframe_rotation_deg,
        odometry_sigmas=tuple(g.odometry_sigmas),
        refine_prior_sigmas=tuple(g.refine_prior_sigmas),
        place_tolerance_m=g.grid_place_tolerance_m,
        robust_kernel=g.robust_kernel,
        kernel_width=g.kernel_width,
    )
    loops = LoopSettings(
        radius_m=g.loop_radius_m,
        angle_deg=g.loop_angle_deg,
        min_gap_keyframes=g.loop_min_gap_keyframes,
        per_keyframe=g.loops_per_keyframe,
        min_fitness=g.loop_min_fitness,
        icp_min_fitness=g.loop_icp_min_fitness,
        icp_relative_change=g.loop_icp_relative_change,
        global_attempts=g.loop_global_attempts,
        max_correction_m=g.loop_max_correction_m,
        point_sigma_m=g.loop_point_sigma_m,
        grid_per_frame=g.grid_loops_per_frame,
    )
    return graph, loops


def tsdf_map(cfg: MappingConfig) -> TsdfMap:
    t = cfg.tsdf
    return TsdfMap(
        voxel_size_m=t.voxel_size_m,
        sdf_trunc_voxels=t.sdf_trunc_voxels,
        block_count=t.block_count,
        depth_max_m=t.depth_max_m,
        device=t.device,
    )


@dataclass
class MappingOutcome:
    """What the stage produced: the pose estimate, the metrics written, seconds per stage."""

    estimate: PoseEstimate
    metrics: dict
    seconds: dict[str, float] = field(default_factory=dict)


def run(seq: Sequence, out: Path, config: SsodConfig, progress: Progress | None = None):
    """Poses, map and evaluation of ``seq`` into the run folder ``out``."""
    out = Path(out)
    start_run(out, seq.path)
    cfg = config.mapping
    write_config(out, config)
    seconds = {}
    started = time.perf_counter()
    graph, loops = graph_settings(cfg)
    with open3d_threads(cfg.pose_threads):
        estimate = estimate_poses(
            seq,
            cfg.poses,
            None if cfg.poses == "gt" else odometry_policy(cfg),
            graph,
            loops,
            progress=(lambda i, n: progress("poses", i, n)) if progress else None,
            workers=pool_workers(cfg.pose_workers),
        )
    seconds["poses"] = time.perf_counter() - started
    posed = [p for p in estimate.poses if p is not None]
    if not posed:
        raise InputError(seq.path, "no frame has a pose: use --poses estimate")
    started = time.perf_counter()
    fused = _fuse(seq, estimate.poses, cfg, progress)
    seconds["tsdf"] = time.perf_counter() - started
    write_tum(out / "trajectory.tum", seq.timestamps, estimate.poses)
    if len(posed) == len(estimate.poses):
        write_kitti(out / "trajectory.kitti", estimate.poses)
    else:  # KITTI has no timestamps: without a pose for every frame there is no KITTI file
        (out / "trajectory.kitti").unlink(missing_ok=True)
    fused.write(out / "map.ply", out / "mesh.ply")
    metrics = _metrics(seq, estimate, seconds, fused)
    imageio.atomic_write_text(out / "map_frame.json", json.dumps(_map_frame(seq, estimate)))
    gt = [seq.pose(i) for i in range(len(seq))] if seq.has_poses else None
    plot_trajectories(
        out / "trajectory.png", estimate.poses, gt, title=f"{seq.path.name}: {cfg.poses}"
    )
    write_metrics(out, metrics)
    return MappingOutcome(estimate, metrics, seconds)


def _map_frame(seq: Sequence, estimate: PoseEstimate) -> dict:
    """Where the map's frame lies in the ground truth's world (for ``ssod align``'s error)."""
    first = next((i for i, p in enumerate(estimate.poses) if p is not None), None)
    gt = None if first is None else seq.pose(first)
    T = None if gt is None else (gt @ np.linalg.inv(estimate.poses[first])).tolist()
    return {"sequence": str(seq.path), "mode": estimate.mode, "T_world_map_gt": T}


def _fuse(seq: Sequence, poses, cfg: MappingConfig, progress: Progress | None) -> TsdfMap:
    fused = tsdf_map(cfg)
    picks = [i for i in range(0, len(seq), cfg.tsdf.every_nth_frame) if poses[i] is not None]
    for n, frame in enumerate(seq.frames(picks)):
        rgb, depth, k = downscaled_rgbd(frame.rgb, frame.depth_m, frame.intrinsics, cfg.tsdf.width)
        fused.integrate(rgb, depth, k.K, poses[frame.index])
        if progress:
            progress("map", n + 1, len(picks))
    return fused


def _metrics(seq: Sequence, estimate: PoseEstimate, seconds: dict, fused: TsdfMap) -> dict:
    total = sum(seconds.values())
    mapping = {
        "mode": estimate.mode,
        "frames": len(seq),
        "keyframes": len(estimate.keyframes),
        "loops_accepted": estimate.loops_accepted,
        "loops_rejected": estimate.loops_rejected,
        "lost_frames": len(estimate.lost_frames),
        "odometry_sources": estimate.odometry_sources,
        "graph": estimate.graph_log,
        "fps": _rate(len(seq), total),
        "poses_fps": _rate(len(seq), seconds["poses"]),
        "odometry_fps": _rate(len(seq), estimate.seconds.get("odometry")),
        "pose_seconds": estimate.seconds,
        "tsdf_fps": _rate(fused.integrated_frames, seconds["tsdf"]),
        "seconds": seconds,
    }
    m = _evaluated(seq, estimate)
    if m is not None:
        mapping.update(
            ate_rmse_m=m.ate_rmse_m,
            ate_pct_path=m.ate_pct_path,
            ate_pct_extent=100 * m.ate_rmse_m / m.extent_m if m.extent_m > 0 else None,
            rpe_trans_rmse_m=m.rpe_trans_rmse_m,
            rpe_rot_rmse_deg=m.rpe_rot_rmse_deg,
            path_length_m=m.path_length_m,
            extent_m=m.extent_m,
        )
    return {"mapping": finite(mapping)}


def _evaluated(seq: Sequence, estimate: PoseEstimate):
    """The trajectory's error against the sequence's poses, or None where there is too little."""
    if not seq.has_poses:
        return None
    gt = [seq.pose(i) for i in range(len(seq))]
    # The given poses need no alignment to themselves: none, so their error is exactly 0.
    align = "none" if estimate.mode == "gt" else "se3"
    try:
        return evaluate(seq.timestamps, estimate.poses, seq.timestamps, gt, align=align)
    except ValueError:  # fewer than 3 frames with both an estimate and a ground-truth pose
        return None


def _rate(count: int, seconds: float | None) -> float | None:
    return count / seconds if seconds else None


# The features' voxel of map alignment: on the demo house's two 300-frame grid maps 8 cm gave
# the same transform as 5 cm (0.28 deg, 5 mm from the truth) in 12 s instead of 31 s.
ALIGN_VOXEL_M = 0.08


def align_runs(run_a: Path, run_b: Path, voxel_m: float = ALIGN_VOXEL_M, min_fitness: float = 0.3,
               threads: int = 1) -> dict:  # fmt: skip
    """Register run B's map to run A's: ``T_A_B`` (B's map frame in A's), written to both runs
    as ``alignment.json``; with ground truth in both, the alignment's error too. ``threads``
    as ``mapping.pose_threads`` (1: the same transform every run)."""
    import open3d as o3d

    from mapping.align import align_maps, alignment_error

    if not voxel_m > 0:
        raise InputError(run_b, f"--voxel must be greater than 0 m, got {voxel_m}")
    clouds = []
    for run in (run_a, run_b):
        path = Path(run) / "map.ply"
        if not path.is_file():
            raise InputError(path, "no map here: run `ssod map` on this run folder first")
        clouds.append(o3d.io.read_point_cloud(str(path)))
    with open3d_threads(threads):
        result = align_maps(clouds[1], clouds[0], voxel_m=voxel_m, min_fitness=min_fitness)
    record = {
        "run_a": str(run_a),
        "run_b": str(run_b),
        "T_A_B": result.T_target_source.tolist(),
        "fitness": result.fitness,
        "inlier_rmse_m": result.inlier_rmse_m,
        "accepted": result.accepted,
    }
    frames = [_read_map_frame(Path(r)) for r in (run_a, run_b)]
    if all(f is not None for f in frames):
        true = np.linalg.inv(frames[0]) @ frames[1]
        rotation_deg, translation_m = alignment_error(result.T_target_source, true)
        record.update(error_rotation_deg=rotation_deg, error_translation_m=translation_m)
    for run in (run_a, run_b):
        imageio.atomic_write_text(Path(run) / "alignment.json", json.dumps(record, indent=2))
    return record


def _read_map_frame(run: Path) -> np.ndarray | None:
    path = run / "map_frame.json"
    if not path.is_file():
        return None
    try:
        T = json.loads(path.read_text()).get("T_world_map_gt")
        return None if T is None else np.array(T, dtype=np.float64).reshape(4, 4)
    except (json.JSONDecodeError, AttributeError, ValueError, TypeError):
        raise InputError(path, "not a map_frame.json written by ssod map") from None
