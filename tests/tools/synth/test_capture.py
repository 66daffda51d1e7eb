"""Camera paths: a robot tour with loops and an AVD-like grid scan, never through geometry."""

from __future__ import annotations

import numpy as np
import pytest

from tools.config import SynthConfig
from tools.synth.capture import AVD_MOVES, camera_pose
from tools.synth.world import build_world


@pytest.fixture(scope="module")
def world():
    return build_world(SynthConfig(seed=2))


def test_camera_pose_uses_opencv_axes():
    T = camera_pose(1.0, 2.0, 1.2, yaw=0.0, pitch=0.0)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # z forward, along +x
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # x right
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


def test_tour_is_a_10hz_robot_drive_with_turns_and_a_loop(world):
    cap = world.capture(1, "trajectory")
    assert len(cap.timestamps_s) == world.cfg.trajectory.frames
    np.testing.assert_allclose(np.diff(cap.timestamps_s), 0.1)
    xyz = cap.T_world_cam[:, :3, 3]
    assert (xyz[:, 2] >= 0.6).all() and (xyz[:, 2] <= 1.4).all()
    assert (world.floor.clearance_at(xyz[:, :2]) >= 0.2).all()  # never in walls or furniture
    steps = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    assert steps.max() < 0.5 / 10 * 1.5  # bounded speed at 10 Hz
    forward = cap.T_world_cam[:, :3, 2]
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.abs(np.diff(yaw)).sum() > 2 * np.pi  # pans and turns in place
    steps_xy = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
    stationary_turns = (steps_xy < 1e-6) & (np.abs(np.diff(yaw)) > 0.05)
    assert stationary_turns.any()
    far_in_time = np.abs(np.arange(len(xyz))[:, None] - np.arange(len(xyz))[None, :]) > 100
    near = np.linalg.norm(xyz[:, None, :2] - xyz[None, :, :2], axis=-1) < 0.3
    assert (far_in_time & near).any()  # the robot comes back: loops exist


def test_grid_scan_has_12_headings_per_position_and_avd_pointers(world):
    cap = world.capture(1, "grid")
    headings = world.cfg.grid.headings
    n = len(cap.timestamps_s)
    assert n % headings == 0 and n >= world.cfg.grid.frames
    xy = cap.T_world_cam[:, :2, 3]
    positions = xy.reshape(-1, headings, 2).mean(1)
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    gaps[np.arange(len(gaps)), np.arange(len(gaps))] = np.inf
    assert gaps.min() >= 0.3 - 0.03
    assert (world.floor.clearance_at(xy) >= 0.2).all()
    forward = cap.T_world_cam[:, :3, 2]
    yaw = np.arctan2(forward[:, 1], forward[:, 0]).reshape(-1, headings)
    turn = np.angle(np.exp(1j * np.diff(yaw, axis=1)))
    np.testing.assert_allclose(np.abs(turn), np.deg2rad(30), atol=np.deg2rad(6))
    for i, moves in enumerate(cap.moves):
        assert set(moves) <= set(AVD_MOVES)
        assert cap.moves[moves["rotate_cw"]]["rotate_ccw"] == i
        if "forward" in moves:
            j = moves["forward"]
            step = xy[j] - xy[i]
            assert (
                step @ forward[i, :2] / np.linalg.norm(step) / np.linalg.norm(forward[i, :2]) > 0.8
            )
    assert sum("forward" in m for m in cap.moves) > n // 4
