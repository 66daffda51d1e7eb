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


def test_rgbd_odometry_recovers_a_perturbed_relative_pose(tour):
    odo = RgbdOdometry(width=160)
    a, b = tour.frame(10), tour.frame(12)
    true = inverse(a.T_world_cam) @ b.T_world_cam
    start = true @ make_T(Rotation.from_rotvec([0, 0.03, 0]).as_matrix(), [0.02, 0, 0.01])
    step = odo.register(odo.prepare(b), odo.prepare(a), start)
    trans, rot = _error(step.T_target_source, true)
    assert trans < 0.01 and rot < 0.5
    assert step.fitness > 0.5
    info = odo.information(odo.prepare(b), odo.prepare(a), step.T_target_source)
    assert info.shape == (6, 6) and np.allclose(info, info.T) and np.linalg.matrix_rank(info) == 6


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


def test_policy_refuses_jumps():
    policy = OdometryPolicy(RgbdOdometry(width=160))
    still = np.eye(4)
    assert policy._plausible(make_T(np.eye(3), [0.05, 0, 0]), still)
    assert not policy._plausible(make_T(np.eye(3), [0.3, 0, 0]), still)
    assert not policy._plausible(
        make_T(Rotation.from_rotvec([0, 0.5, 0]).as_matrix(), [0, 0, 0]), still
    )
