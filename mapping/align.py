"""Registering one map into another: FPFH features, RANSAC global registration, then ICP.

Two scans of one home share no coordinate frame unless something ties them: this finds the rigid
transform that puts the source map onto the target map from geometry alone. Open3D does all the
work; this module fixes the recipe (scales, checkers, acceptance) in one place.

Fitness, as Open3D defines it: the share of the (downsampled) source points whose nearest target
point lies within the correspondence distance after the transform. It is an overlap ratio: the
two grid scans of a synthetic house (objects moved between them) reached 0.95, a random cloud
against a house map 0.06. ``inlier_rmse_m`` is the RMS distance over those inlier pairs only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

reg = o3d.pipelines.registration

# Fewer points than this after downsampling cannot give a meaningful feature match.
MIN_POINTS = 30


@dataclass(frozen=True, eq=False)
class Alignment:
    """The transform mapping source coordinates into the target frame, and how well it fits.

    ``T_target_source`` is 4x4 float64; ``fitness`` and ``inlier_rmse_m`` are those of the final
    ICP at the fine scale (see the module docstring); ``accepted`` is ``fitness >= min_fitness``.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse_m: float
    accepted: bool

    def __post_init__(self) -> None:
        T = np.array(self.T_target_source, dtype=np.float64)
        T.setflags(write=False)
        object.__setattr__(self, "T_target_source", T)


def align_maps(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    *,
    voxel_m: float = 0.05,
    max_correspondence_m: float | None = None,
    ransac_iterations: int = 100_000,
    ransac_confidence: float = 0.999,
    min_fitness: float = 0.3,
    seed: int = 0,
) -> Alignment:
    """Register ``source`` into ``target`` (legacy clouds, metres) without an initial guess.

    Both clouds are downsampled to ``voxel_m``; FPFH features (normals over 2 voxels, features
    over 5) are matched and RANSAC (``ransac_iterations`` at most, seeded with ``seed``) picks a
    coarse transform, which point-to-plane ICP refines on clouds downsampled to ``voxel_m / 2``
    with correspondences up to ``max_correspondence_m`` (default ``voxel_m``).
    """
    fine_m = voxel_m / 2
    max_correspondence_m = voxel_m if max_correspondence_m is None else max_correspondence_m
    src, src_features = _features(source, voxel_m)
    tgt, tgt_features = _features(target, voxel_m)
    if len(src.points) < MIN_POINTS or len(tgt.points) < MIN_POINTS:
        return Alignment(np.eye(4), 0.0, 0.0, False)
    T_coarse = _global_registration(
        src, tgt, src_features, tgt_features, voxel_m, ransac_iterations, ransac_confidence, seed
    )
    result = reg.registration_icp(
        _with_normals(source.voxel_down_sample(fine_m), fine_m),
        _with_normals(target.voxel_down_sample(fine_m), fine_m),
        max_correspondence_m,
        T_coarse,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=60),
    )
    fitness = float(result.fitness)
    return Alignment(
        T_target_source=np.array(result.transformation, dtype=np.float64),
        fitness=fitness,
        inlier_rmse_m=float(result.inlier_rmse),
        accepted=fitness >= min_fitness,
    )


def alignment_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """``(rotation_deg, translation_m)`` between two rigid transforms: the angle of
    ``R_est^T R_true`` and the distance between their translations."""
    R = np.asarray(T_est)[:3, :3].T @ np.asarray(T_true)[:3, :3]
    # The rotation vector's length, not arccos of the trace: arccos loses precision near zero.
    rotation_deg = float(np.degrees(Rotation.from_matrix(R).magnitude()))
    translation_m = float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_true)[:3, 3]))
    return rotation_deg, translation_m


def _with_normals(cloud: o3d.geometry.PointCloud, voxel_m: float) -> o3d.geometry.PointCloud:
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_m, max_nn=30))
    return cloud


def _features(cloud: o3d.geometry.PointCloud, voxel_m: float):
    down = _with_normals(cloud.voxel_down_sample(voxel_m), voxel_m)
    features = reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100)
    )
    return down, features


def _global_registration(
    src, tgt, src_features, tgt_features, voxel_m, iterations, confidence, seed
) -> np.ndarray:
    distance = 1.5 * voxel_m
    # Open3D's RANSAC draws from one global generator: seeding it makes runs repeatable.
    o3d.utility.random.seed(seed)
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        src_features,
        tgt_features,
        True,  # mutual filter: keep only feature matches that are each other's nearest
        distance,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(distance),
        ],
        reg.RANSACConvergenceCriteria(iterations, confidence),
    )
    return np.array(result.transformation, dtype=np.float64)
