"""Odometry: each estimator recovers ground-truth motion; the policy never stops."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.frame import Frame
from mapping.geometry import inverse, make_T
from mapping.odometry import (
    KissOdometry,
    OdometryPolicy,
    RgbdOdometry,
    coarse_icp,
    kiss_config,
)
from mapping.readers import open_sequence


def _error(T_est, T_true):
    d = inverse(T_true) @ T_est
    return np.linalg.norm(d[:3, 3]), np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())


@pytest.fixture(scope="module")
def frames(exact_world):
    seq = open_sequence(exact_world / "grid_1")
    return [seq.frame(i) for i in range(4)]  # one position, headings 30 degrees apart


@pytest.fixture(scope="module")
def tour(exact_world):
    return open_sequence(exact_world / "trajectory_1")


@pytest.mark.parametrize("method", ["hybrid", "intensity", "depth"])
def test_rgbd_odometry_recovers_a_perturbed_relative_pose(tour, method):
    odo = RgbdOdometry(width=160, method=method)
    a, b = tour.frame(10), tour.frame(12)
    true = inverse(a.T_world_cam) @ b.T_world_cam
    start = true @ make_T(Rotation.from_rotvec([0, 0.03, 0]).as_matrix(), [0.02, 0, 0.01])
    step = odo.register(odo.prepare(b), odo.prepare(a), start)
    trans, rot = _error(step.T_target_source, true)
    assert trans < 0.01 and rot < 0.5
    assert step.fitness > 0.5
    info = odo.information(odo.prepare(b), odo.prepare(a), step.T_target_source)
    assert info.shape == (6, 6) and np.allclose(info, info.T) and np.linalg.matrix_rank(info) == 6


@pytest.mark.parametrize("method", ["hybrid", "intensity", "depth"])
def test_rgbd_odometry_runs_open3ds_multi_scale_loop(tour, method):
    """rgbd_odometry_multi_scale's answer on the same images, to its pyramid's border pixels
    (a few iterations a level: a wrong level order or a level left out is off by ~1 mm)."""
    import open3d as o3d

    from mapping.camera import downscaled_rgbd

    odo = RgbdOdometry(width=160, method=method, iterations=(3, 2, 1))
    a, b = tour.frame(10), tour.frame(12)
    start = inverse(a.T_world_cam) @ b.T_world_cam @ make_T(np.eye(3), [0.01, 0, 0])
    ours = odo.register(odo.prepare(b), odo.prepare(a), start)
    images = []
    for f in (b, a):
        rgb, depth, small = downscaled_rgbd(f.rgb, f.depth_m, f.intrinsics, 160)
        images.append(o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255),
            o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
        ))  # fmt: skip
    O = o3d.t.pipelines.odometry  # noqa: N806
    kind = {"hybrid": O.Method.Hybrid, "intensity": O.Method.Intensity}.get(method)
    theirs = O.rgbd_odometry_multi_scale(
        *images, o3d.core.Tensor(small.K), o3d.core.Tensor(start), 1.0, odo.depth_max_m,
        odo.criteria, kind or O.Method.PointToPlane,
        O.OdometryLossParams(depth_outlier_trunc=odo.depth_diff_m),
    )  # fmt: skip
    trans, rot = _error(ours.T_target_source, theirs.transformation.numpy())
    # The photometric residual alone is the touchiest: 1e-5 to 1.5e-4 m from the same frames,
    # by the thread count; the geometric ones agree to 1e-7.
    assert trans < (5e-4 if method == "intensity" else 1e-4) and rot < 0.02
    assert abs(ours.fitness - theirs.fitness) < 1e-3


def test_an_unknown_method_is_refused(tour):
    odo = RgbdOdometry(width=160)
    frame = odo.prepare(tour.frame(10))
    with pytest.raises(ValueError, match="unknown RGB-D odometry method"):
        odo.register(frame, frame, np.eye(4), "photometric")


def test_rgbd_registration_repeats_bit_for_bit(tour):
    # Open3D's own pyramid (Image.PyrDown) rounds some border pixels one way or the other
    # depending on where its buffers lie: the same frames, prepared again, gave other poses.
    # (On one thread, as the mapping stage runs it: Open3D's reductions sum in thread order.)
    from mapping.threads import open3d_threads

    odo = RgbdOdometry(width=160)
    frames = [tour.frame(i) for i in range(8)]
    runs = []
    with open3d_threads(1):
        for _ in range(2):
            prepared = [odo.prepare(f) for f in frames]
            runs.append([odo.register(b, a, np.eye(4)).T_target_source
                         for a, b in zip(prepared, prepared[1:])])  # fmt: skip
    assert all(np.array_equal(p, q) for p, q in zip(*runs))


def test_kiss_config_is_tuned_for_depth_cameras_or_left_at_its_defaults():
    default, tuned = kiss_config(tuned=False), kiss_config(voxel_size_m=0.07)
    assert default.data.max_range == 100.0 and default.mapping.voxel_size == 1.0
    assert tuned.data.max_range == 5.0 and not tuned.data.deskew
    assert tuned.mapping.voxel_size == 0.07  # set explicitly: load_config derives it from range


def test_kiss_pair_and_coarse_icp_pull_in_an_offset_guess(tour):
    a, b = tour.frame(0), tour.frame(3)
    true = inverse(a.T_world_cam) @ b.T_world_cam
    step = KissOdometry(stride=2, voxel_size_m=0.05).pair(b, a)
    assert step is not None and _error(step.T_target_source, true)[0] < 0.05
    odo = RgbdOdometry(width=160)
    guess = true @ make_T(np.eye(3), [0.15, 0.0, 0.1])
    T, fitness = coarse_icp(odo.prepare(b), odo.prepare(a), guess)
    assert _error(T, true)[0] < 0.03 and fitness > 0.5
    # Loop verification's looser stop (LoopSettings.icp_relative_change) pulls it in as far.
    loose, loose_fitness = coarse_icp(odo.prepare(b), odo.prepare(a), guess, relative_change=1e-4)
    assert _error(loose, true)[0] < 0.03 and loose_fitness > 0.5


def test_policy_tracks_the_tour(tour):
    policy = OdometryPolicy(RgbdOdometry(width=160), KissOdometry())
    pose = tour.pose(0)
    for i, frame in enumerate(tour):
        step = policy.step(frame)
        if step is None:
            continue
        assert not step.lost
        pose = pose @ step.T_target_source
        if i % 5 == 0:
            policy.make_reference()
    trans, rot = _error(pose, tour.pose(len(tour) - 1))
    assert trans < 0.03 and rot < 2.0


def test_policy_flags_a_frame_without_depth_and_goes_on(tour):
    policy = OdometryPolicy(RgbdOdometry(width=160), KissOdometry())
    first = tour.frame(0)
    blank = Frame(1, 0.1, "blank", first.rgb, np.zeros_like(first.depth_m), first.intrinsics)
    assert policy.step(first) is None
    step = policy.step(blank)
    assert step.lost and step.source == "velocity"
    assert policy.step(tour.frame(2)) is not None


def test_policy_believes_motions_near_the_prediction_or_rest_only():
    policy = OdometryPolicy(RgbdOdometry(width=160))
    still, moving = np.eye(4), make_T(np.eye(3), [0.07, 0, 0])  # 7 cm a frame
    shift = lambda x: make_T(np.eye(3), [x, 0, 0])  # noqa: E731
    assert policy._plausible(shift(0.05), still, still)
    assert not policy._plausible(shift(0.3), still, still)
    turn = make_T(Rotation.from_rotvec([0, 0.5, 0]).as_matrix(), [0, 0, 0])
    assert not policy._plausible(turn, still, still)
    assert policy._plausible(shift(-0.07), moving, still)  # reversed: 14 cm off the prediction
    assert not policy._plausible(shift(0.2), moving, still)  # 13 cm off it, 20 cm off rest
    # A keyframe try's rest is where the previous frame was, not the keyframe itself.
    ref_prev = shift(0.2)
    assert policy._plausible(ref_prev, ref_prev @ moving, ref_prev)
    assert not policy._plausible(np.eye(4), ref_prev @ moving, ref_prev)


def test_policy_follows_a_turn_that_reverses(tour):
    # The tour turns in place ever faster (to ~5 degrees a frame); played forward then back,
    # the constant-velocity guess at the reversal is off by both turns (~10 degrees).
    order = [*range(14, 30), *range(28, 13, -1)]
    policy = OdometryPolicy(RgbdOdometry(width=160), KissOdometry())
    pose, lost = tour.pose(order[0]), 0
    for n, i in enumerate(order):
        step = policy.step(tour.frame(i))
        if step is None:
            continue
        lost += step.lost
        pose = pose @ step.T_target_source
        if n % 5 == 0:
            policy.make_reference()
    assert lost == 0
    trans, rot = _error(pose, tour.pose(order[-1]))
    assert trans < 0.03 and rot < 2.0
