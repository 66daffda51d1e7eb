from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.geometry import (
    T_from_xyz_quat_xyzw,
    backproject,
    box_iou,
    interpolate_poses,
    inverse,
    make_T,
    min_box_size_px,
    project,
    rigidity_problem,
    transform_points,
    xyz_quat_xyzw_from_T,
)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return np.stack([make_T(R[k], rng.normal(size=3) * 3) for k in range(n)])


def spin(t: float) -> np.ndarray:
    """Constant linear and angular velocity: lerp + slerp reproduce it exactly."""
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R = Rotation.from_rotvec(axis * (0.2 + 2.5 * t)).as_matrix()
    return make_T(R, [1.0 - t, 0.5 * t, 2.0 + 3.0 * t])


def test_interpolation_matches_analytic_motion():
    times = np.array([0.0, 0.4, 1.0, 1.1])
    poses = np.stack([spin(t) for t in times])
    query = np.array([0.0, 0.1, 0.4, 0.55, 0.99, 1.05, 1.1])
    for t, got in zip(query, interpolate_poses(times, poses, query)):
        np.testing.assert_allclose(got, spin(t), atol=1e-9, rtol=0)


def test_interpolation_outside_the_range_is_none():
    times = np.array([1.0, 2.0])
    poses = np.stack([spin(t) for t in times])
    out = interpolate_poses(times, poses, np.array([0.999, 1.5, 2.001]))
    assert out[0] is None and out[2] is None and out[1] is not None


def test_interpolation_hits_samples_exactly():
    times = np.array([0.0, 1.0, 2.0])
    poses = random_poses(3)
    out = interpolate_poses(times, poses, times)
    for got, want in zip(out, poses):
        np.testing.assert_array_equal(got, want)


def test_interpolation_with_one_sample():
    poses = random_poses(1)
    out = interpolate_poses(np.array([5.0]), poses, np.array([4.0, 5.0, 6.0]))
    assert out[0] is None and out[2] is None
    np.testing.assert_array_equal(out[1], poses[0])


def test_inverse_of_random_poses():
    for T in random_poses(20):
        np.testing.assert_allclose(T @ inverse(T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(inverse(T), np.linalg.inv(T), atol=1e-12)


def test_quaternion_round_trip():
    for T in random_poses(20, seed=3):
        xyz, q = xyz_quat_xyzw_from_T(T)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(T_from_xyz_quat_xyzw(xyz, q), T, atol=1e-12)
        np.testing.assert_allclose(T_from_xyz_quat_xyzw(xyz, -q), T, atol=1e-12)


def test_quaternion_of_known_rotation():
    T = make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1, 2, 3])
    xyz, q = xyz_quat_xyzw_from_T(T)
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(xyz, [1, 2, 3])


def test_rigidity_problem_catches_perturbations():
    T = random_poses(1)[0]
    assert rigidity_problem(T) is None
    scaled = T.copy()
    scaled[:3, :3] *= 1.001
    assert "orthonormal" in rigidity_problem(scaled)
    reflected = T.copy()
    reflected[:3, 0] *= -1
    assert "det" in rigidity_problem(reflected)
    nan = T.copy()
    nan[0, 3] = np.nan
    assert "NaN" in rigidity_problem(nan)
    bottom = T.copy()
    bottom[3, 0] = 0.1
    assert "last row" in rigidity_problem(bottom)
    assert "not 4x4" in rigidity_problem(np.eye(3))


def test_box_iou_known_values():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [2, 2, 2, 8]])
    np.testing.assert_allclose(box_iou(a, b), [[1.0, 50 / 150, 0.0, 0.0]])


def test_box_iou_of_shifted_box():
    # Shift a w x h box by d along x: IoU = (w - d) / (w + d).
    box = np.array([3.0, 4.0, 23.0, 14.0])
    for d in (0.0, 1.5, 7.0, 19.0):
        shifted = box + [d, 0, d, 0]
        assert box_iou(box, shifted)[0, 0] == pytest.approx((20 - d) / (20 + d))
    assert box_iou(np.zeros((0, 4)), box).shape == (0, 1)


def test_project_backproject_round_trip():
    K = np.array([[50.0, 0, 15.5], [0, 52.0, 11.5], [0, 0, 1]])
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, (24, 32)).astype(np.float32)
    T = random_poses(1, seed=7)[0]
    points_cam = backproject(depth, K).reshape(-1, 3)
    uv, z = project(K, T, transform_points(T, points_cam))
    u, v = np.meshgrid(np.arange(32), np.arange(24))
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-6)
    np.testing.assert_allclose(z, depth.ravel(), rtol=1e-6)


def test_min_box_size_scales_with_resolution():
    assert min_box_size_px(1920, 1080) == (100.0, 75.0)
    assert min_box_size_px(960, 540) == (50.0, 37.5)
