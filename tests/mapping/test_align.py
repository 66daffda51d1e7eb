from __future__ import annotations

import copy

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from mapping.align import Alignment, align_maps, alignment_error
from mapping.geometry import inverse, make_T, transform_points
from mapping.readers import open_sequence
from mapping.threads import open3d_threads
from mapping.tsdf import TsdfMap


@pytest.fixture(scope="module")
def scan_maps(tmp_path_factory) -> tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud]:
    """The fused grid scans of one tiny house, scan 1 and scan 2 (objects moved)."""
    from tests.conftest import tiny_synth_config
    from tools.synth.world import generate_world

    world = tmp_path_factory.mktemp("align") / "world"
    generate_world(world, tiny_synth_config(scans=2, captures=["grid"], grid={"frames": 48}))
    clouds = []
    for scene in ("grid_1", "grid_2"):
        tsdf = TsdfMap(device="cpu", block_count=2048)
        for frame in open_sequence(world / scene):
            tsdf.integrate_frame(frame)
        clouds.append(tsdf.point_cloud())
    return clouds[0], clouds[1]


def known_motion(seed: int = 3) -> np.ndarray:
    """A rigid motion: 25 degrees of yaw, a 2 degree tilt, 0.8 m of shift in a random direction."""
    rng = np.random.default_rng(seed)
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    tilt = Rotation.from_rotvec(np.radians(2.0) * tilt_axis / np.linalg.norm(tilt_axis))
    R = (Rotation.from_euler("z", 25.0, degrees=True) * tilt).as_matrix()
    shift = rng.normal(size=3)
    return make_T(R, 0.8 * shift / np.linalg.norm(shift))


def test_two_scans_of_one_synthetic_house_are_aligned_within_2cm(scan_maps):
    scan_a, scan_b = scan_maps
    T_a_b = known_motion()
    # Scan B in a frame of its own: T_a_b is then exactly the transform that puts it back on A.
    moved_b = copy.deepcopy(scan_b).transform(inverse(T_a_b))
    result = align_maps(moved_b, scan_a)
    rotation_deg, translation_m = alignment_error(result.T_target_source, T_a_b)
    points = np.asarray(moved_b.points)
    displacement = np.linalg.norm(
        transform_points(result.T_target_source, points) - transform_points(T_a_b, points), axis=1
    )
    print(
        f"alignment error: {rotation_deg:.4f} deg, {translation_m * 1000:.2f} mm; points moved "
        f"{displacement.max() * 1000:.2f} mm at most; fitness {result.fitness:.3f}, "
        f"inlier rmse {result.inlier_rmse_m * 1000:.1f} mm"
    )
    assert result.accepted and result.fitness > 0.6
    assert displacement.max() < 0.02
    assert translation_m < 0.02 and rotation_deg < 1.0


def test_a_random_cloud_is_not_accepted(scan_maps):
    scan_a, _ = scan_maps
    points = np.asarray(scan_a.points)
    rng = np.random.default_rng(0)
    noise = rng.uniform(points.min(axis=0), points.max(axis=0), size=(5_000, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(noise))
    result = align_maps(cloud, scan_a, ransac_iterations=2_000)
    assert not result.accepted and result.fitness < 0.3


def test_the_same_seed_gives_the_same_alignment(scan_maps):
    scan_a, scan_b = scan_maps
    moved_b = copy.deepcopy(scan_b).transform(inverse(known_motion()))
    # On several threads RANSAC's draws and ICP's sums come in any order (mapping.threads).
    with open3d_threads(1):
        first = align_maps(moved_b, scan_a, voxel_m=0.1, seed=7)
        second = align_maps(moved_b, scan_a, voxel_m=0.1, seed=7)
    np.testing.assert_array_equal(first.T_target_source, second.T_target_source)


def test_clouds_too_small_to_match_are_not_accepted():
    few = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.random.default_rng(1).random((5, 3)))
    )
    result = align_maps(few, few)
    assert not result.accepted and result.fitness == 0.0
    np.testing.assert_array_equal(result.T_target_source, np.eye(4))
    assert isinstance(result, Alignment) and not result.T_target_source.flags.writeable


def test_alignment_error_of_known_transforms():
    T_true = make_T(Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), [1, 2, 3])
    assert alignment_error(T_true, T_true) == (0.0, 0.0)
    nudge = make_T(Rotation.from_rotvec([0.0, 0.0, np.radians(0.5)]).as_matrix(), [0, 0, 0])
    rotation_deg, translation_m = alignment_error(T_true @ nudge, T_true)
    assert rotation_deg == pytest.approx(0.5, abs=1e-9) and translation_m == pytest.approx(0.0)
    shifted = T_true.copy()
    shifted[:3, 3] += [0.03, 0.0, -0.04]
    assert alignment_error(shifted, T_true) == pytest.approx((0.0, 0.05), abs=1e-12)
