"""Trajectory files (TUM, KITTI), accuracy against ground truth with evo, and a top-view plot.

Poses are camera-to-world ``T_world_cam`` 4x4 float64 throughout. Estimates may be missing for
some frames (None or NaN): writers and metrics skip those, the metrics count them.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.geometry import GeometryException
from evo.core.trajectory import PoseTrajectory3D
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mapping.geometry import xyz_quat_xyzw_from_T
from mapping.imageio import atomic_write_bytes, atomic_write_text
from mapping.tum import read_groundtruth

ALIGNMENTS = ("se3", "sim3", "none")

PoseList = Sequence[np.ndarray | None] | np.ndarray


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Accuracy of an estimated trajectory against ground truth over the matched frames.

    ATE: absolute translation error after aligning the estimate to the ground truth (SE(3) by
    default). RPE: relative error between consecutive matched frames (delta = 1 frame), in
    translation (m) and rotation (deg). ``path_length_m`` and ``extent_m`` (the diagonal of the
    ground-truth positions' xy bounding box, the scale grid scans are judged against) are over
    the matched ground-truth poses. ``skipped`` counts estimates that were None or not finite.
    """

    ate_rmse_m: float
    ate_mean_m: float
    ate_max_m: float
    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    path_length_m: float
    ate_pct_path: float
    extent_m: float
    matched: int
    skipped: int


def write_tum(path: str | Path, timestamps_s: Sequence[float], poses: PoseList) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (camera-to-world), atomically.

    Numbers are written in full precision (shortest repr that reads back exactly); frames whose
    pose is None or not finite are left out.
    """
    if len(timestamps_s) != len(poses):
        raise ValueError(f"{len(timestamps_s)} timestamps but {len(poses)} poses")
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(timestamps_s, poses):
        if _valid(T):
            xyz, q = xyz_quat_xyzw_from_T(np.asarray(T, dtype=np.float64))
            lines.append(" ".join(repr(float(v)) for v in (t, *xyz, *q)))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and camera-to-world poses (Nx4x4) of a TUM trajectory file, by time.

    Bad lines raise ``InputError`` naming the file and line.
    """
    return read_groundtruth(path)


def write_kitti(path: str | Path, poses: PoseList) -> None:
    """Write KITTI poses: the top 3x4 of each pose, row-major, 12 numbers a line, atomically.

    KITTI has no timestamps (line k is frame k), so every pose must be present and finite.
    """
    lines = []
    for k, T in enumerate(poses):
        if not _valid(T):
            raise ValueError(f"pose {k} is missing or not finite; KITTI needs one for every frame")
        lines.append(" ".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64)[:3].ravel()))
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def evaluate(
    est_times: Sequence[float],
    est_poses: PoseList,
    gt_times: Sequence[float],
    gt_poses: PoseList,
    *,
    align: str = "se3",
    max_time_diff_s: float = 0.01,
) -> TrajectoryMetrics:
    """ATE and RPE of the estimate against ground truth, with evo.

    Estimate and ground truth are associated by nearest timestamp within ``max_time_diff_s``;
    ``align`` is ``se3`` (rigid Umeyama alignment of the estimate onto the ground truth),
    ``sim3`` (with scale) or ``none``. Raises ValueError with fewer than 2 matched frames (3 when
    aligning).
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    est, skipped = _evo_trajectory(est_times, est_poses, "estimate")
    gt, _ = _evo_trajectory(gt_times, gt_poses, "ground truth")
    if est is None or gt is None:
        raise ValueError("no valid poses to evaluate")
    try:
        gt, est = sync.associate_trajectories(gt, est, max_diff=max_time_diff_s)
    except sync.SyncException as e:
        raise ValueError(str(e)) from None
    matched = est.num_poses
    if matched < (2 if align == "none" else 3):
        raise ValueError(f"only {matched} frames matched in time: too few to evaluate")
    if align != "none":
        try:
            est.align(gt, correct_scale=align == "sim3")
        except GeometryException:
            # Positions alone cannot fix a rotation when the camera only turned in place:
            # align the first poses instead.
            est.align_origin(gt)
    ate = _statistics(metrics.APE(metrics.PoseRelation.translation_part), gt, est)
    rpe_t = _statistics(_rpe(metrics.PoseRelation.translation_part), gt, est)
    rpe_r = _statistics(_rpe(metrics.PoseRelation.rotation_angle_deg), gt, est)
    path_length = float(gt.path_length)
    xy = gt.positions_xyz[:, :2]
    return TrajectoryMetrics(
        ate_rmse_m=ate["rmse"],
        ate_mean_m=ate["mean"],
        ate_max_m=ate["max"],
        rpe_trans_rmse_m=rpe_t["rmse"],
        rpe_rot_rmse_deg=rpe_r["rmse"],
        path_length_m=path_length,
        ate_pct_path=100.0 * ate["rmse"] / path_length if path_length > 0 else float("nan"),
        extent_m=float(np.linalg.norm(xy.max(axis=0) - xy.min(axis=0))),
        matched=int(matched),
        skipped=skipped,
    )


def plot_trajectories(
    path_png: str | Path, est_poses: PoseList, gt_poses: PoseList | None = None, title: str = ""
) -> None:
    """A top view (world x, y in metres) of the estimate over the ground truth, as PNG,
    atomically; each start is marked, missing poses leave gaps."""
    # A bare Figure with the Agg canvas: no pyplot state, no GUI backend, safe in threads.
    fig = Figure(figsize=(6.0, 6.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    # Ground truth first, dashed, with a larger hollow start marker that the estimate's can't hide.
    curves = ((gt_poses, "ground truth", "black", "--", 10), (est_poses, "estimate", "C0", "-", 5))
    for poses, label, color, linestyle, marker_size in curves:
        if poses is None:
            continue
        xy = _xy(poses)
        ax.plot(xy[:, 0], xy[:, 1], color=color, linestyle=linestyle, linewidth=1.2, label=label)
        start = xy[np.flatnonzero(np.isfinite(xy[:, 0]))[:1]]
        ax.plot(
            start[:, 0],
            start[:, 1],
            color=color,
            linestyle="none",
            marker="o",
            markersize=marker_size,
            markerfacecolor="none" if linestyle == "--" else color,
            label=f"{label} start",
        )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", bbox_inches="tight")
    atomic_write_bytes(path_png, buffer.getvalue())


def _valid(T) -> bool:
    return T is not None and np.all(np.isfinite(T))


def _evo_trajectory(times, poses, name: str) -> tuple[PoseTrajectory3D | None, int]:
    """The valid poses as an evo trajectory (None if there are none) and how many were not."""
    if len(times) != len(poses):
        raise ValueError(f"{name}: {len(times)} timestamps but {len(poses)} poses")
    keep = [k for k, T in enumerate(poses) if _valid(T)]
    skipped = len(poses) - len(keep)
    if not keep:
        return None, skipped
    se3 = [np.asarray(poses[k], dtype=np.float64) for k in keep]
    stamps = np.asarray(times, dtype=np.float64)[keep]
    return PoseTrajectory3D(poses_se3=se3, timestamps=stamps, name=name), skipped


def _rpe(relation: metrics.PoseRelation) -> metrics.RPE:
    return metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)


def _statistics(metric, gt: PoseTrajectory3D, est: PoseTrajectory3D) -> dict[str, float]:
    metric.process_data((gt, est))
    return {k: float(v) for k, v in metric.get_all_statistics().items()}


def _xy(poses: PoseList) -> np.ndarray:
    """World x, y of each pose (Nx2), NaN where a pose is missing."""
    xy = [np.asarray(T)[:2, 3] if _valid(T) else (np.nan, np.nan) for T in poses]
    return np.array(xy, dtype=np.float64).reshape(-1, 2)
