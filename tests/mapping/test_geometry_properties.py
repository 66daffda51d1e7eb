"""Property tests of the geometry: poses compose and invert, projections round-trip, IoU and
the size filter behave as boxes do under scaling."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mapping.geometry import (
    T_from_xyz_quat_xyzw,
    box_iou,
    inverse,
    make_T,
    orthonormalized,
    project,
    rigidity_problem,
    transform_points,
    xyz_quat_xyzw_from_T,
)
from perception.proposals import large_enough

unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = st.tuples(*[st.floats(-50.0, 50.0, allow_nan=False)] * 3)
poses = st.builds(lambda q, t: make_T(Rotation.from_quat(q).as_matrix(), t), quaternions,
                  translations)  # fmt: skip
coordinate = st.floats(0.0, 2000.0, allow_nan=False)
sides = st.floats(1.0, 800.0, allow_nan=False)
boxes = st.builds(lambda x, y, w, h: np.array([x, y, x + w, y + h]), coordinate, coordinate,
                  sides, sides)  # fmt: skip


@given(poses, poses)
def test_poses_compose_and_invert_as_rigid_transforms(a, b):
    assert rigidity_problem(a @ b) is None
    np.testing.assert_allclose(inverse(a) @ a, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(inverse(a @ b), inverse(b) @ inverse(a), atol=1e-9)


@given(poses)
def test_tum_quaternions_round_trip(T):
    xyz, q = xyz_quat_xyzw_from_T(T)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-9
    np.testing.assert_allclose(T_from_xyz_quat_xyzw(xyz, q), T, atol=1e-9)


@given(poses, st.floats(-0.01, 0.01), st.integers(0, 8))
def test_orthonormalized_repairs_a_slightly_off_rotation(T, noise, entry):
    off = T.copy()
    off[entry // 3, entry % 3] += noise
    fixed = orthonormalized(off)
    assert rigidity_problem(fixed) is None
    np.testing.assert_allclose(fixed, T, atol=0.05)


@given(poses, st.floats(1.2, 5.0), st.integers(0, 2))
def test_a_scaled_or_sheared_pose_is_named_not_rigid(T, factor, axis):
    bad = T.copy()
    bad[:3, axis] *= factor
    assert rigidity_problem(bad) is not None


@given(
    poses,
    st.lists(st.tuples(unit, unit, st.floats(0.3, 20.0)), min_size=1, max_size=20),
    st.floats(100.0, 2000.0),
    st.floats(100.0, 2000.0),
)
def test_projected_points_lift_back_to_the_same_world_points(T_world_cam, cam_xyz, fx, fy):
    K = np.array([[fx, 0, 320.0], [0, fy, 240.0], [0, 0, 1]])
    cam = np.array([(x * z, y * z, z) for x, y, z in cam_xyz])
    world = transform_points(T_world_cam, cam)
    uv, z = project(K, T_world_cam, world)
    lifted = np.stack([(uv[:, 0] - 320.0) / fx * z, (uv[:, 1] - 240.0) / fy * z, z], axis=1)
    np.testing.assert_allclose(transform_points(T_world_cam, lifted), world, atol=1e-6)
    np.testing.assert_allclose(z, cam[:, 2], atol=1e-9)


@given(boxes, boxes, st.sampled_from([0.25, 0.5, 2.0, 4.0]))
def test_iou_is_symmetric_bounded_and_scale_free(a, b, scale):
    iou = box_iou(a, b)[0, 0]
    assert 0.0 <= iou <= 1.0
    assert iou == box_iou(b, a)[0, 0]
    assert box_iou(a, a)[0, 0] == 1.0
    assert abs(box_iou(a * scale, b * scale)[0, 0] - iou) < 1e-12
    shifted = a + np.array([a[2] - a[0] + 1.0, 0, a[2] - a[0] + 1.0, 0])
    assert box_iou(a, shifted)[0, 0] == 0.0  # side by side


@settings(max_examples=200)
@given(st.lists(boxes, min_size=1, max_size=8), st.sampled_from([0.25, 0.5, 2.0, 4.0]),
       st.sampled_from([(640, 480), (1920, 1080), (320, 240)]))  # fmt: skip
def test_the_size_filter_scales_with_the_image(found, scale, size):
    # The paper's 100x75 at 1920x1080 is a share of the frame: a box and its frame scaled by
    # the same power of two (exact in floating point) pass or fail together.
    found = np.array(found)
    width, height = size
    scaled = large_enough(found * scale, int(width * scale), int(height * scale))
    assert (scaled == large_enough(found, width, height)).all()
