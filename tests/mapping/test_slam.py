"""Poses for a whole sequence: ground truth, estimated, refined from noisy poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.geometry import make_T
from mapping.odometry import KissOdometry, OdometryPolicy, RgbdOdometry
from mapping.readers import open_sequence
from mapping.slam import estimate_poses, in_order
from mapping.threads import open3d_threads
from mapping.trajectory import evaluate


def _policy():
    return OdometryPolicy(RgbdOdometry(width=160), KissOdometry())


def _ate(seq, poses):
    gt = [seq.pose(i) for i in range(len(seq))]
    return evaluate(seq.timestamps, poses, seq.timestamps, gt).ate_rmse_m


def test_gt_mode_hands_back_the_sequence_poses(tiny_world):
    seq = open_sequence(tiny_world / "grid_1")
    est = estimate_poses(seq, "gt")
    assert all(np.array_equal(p, seq.pose(i)) for i, p in enumerate(est.poses))


def test_estimate_tracks_a_tour_within_tolerance(exact_world):
    seq = open_sequence(exact_world / "trajectory_1")
    est = estimate_poses(seq, "estimate", _policy())
    assert len(est.poses) == len(seq) and len(est.keyframes) >= 3
    assert np.allclose(est.poses[0], np.eye(4))  # from scratch: the first camera is the origin
    assert _ate(seq, est.poses) < 0.03
    assert not est.lost_frames
    assert "pose graph" in est.graph_log


def test_refine_pulls_noisy_poses_back(exact_world):
    seq = open_sequence(exact_world / "trajectory_1")
    rng = np.random.default_rng(0)
    noisy = []
    for r in seq.records:
        jitter = make_T(
            Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix(), rng.normal(0, 0.03, 3)
        )
        noisy.append(dataclasses.replace(r, T_world_cam=r.T_world_cam @ jitter))
    given = dataclasses.replace(seq, records=noisy)
    est = estimate_poses(given, "refine", _policy())
    assert _ate(seq, est.poses) < 0.5 * _ate(seq, [given.pose(i) for i in range(len(given))])


def test_unknown_mode_is_refused(tiny_world):
    with pytest.raises(ValueError, match="unknown pose mode"):
        estimate_poses(open_sequence(tiny_world / "grid_1"), "magic")


def test_nominal_moves_match_the_synthetic_grid_scan(tiny_world):
    from mapping.geometry import inverse
    from mapping.slam import is_grid_scan, nominal_move

    seq = open_sequence(tiny_world / "grid_1")
    assert is_grid_scan(seq) and not is_grid_scan(open_sequence(tiny_world / "trajectory_1"))
    left = nominal_move("rotate_ccw")
    assert left[0, 2] < 0  # turning counter-clockwise seen from above looks left (-x)
    assert np.allclose(nominal_move("rotate_cw"), inverse(left))
    checked = 0
    for a, links in seq.adjacency.items():
        for link in links:
            if link.move.startswith("rotate"):
                true = inverse(seq.pose(a)) @ seq.pose(link.index)
                d = inverse(true) @ nominal_move(link.move)
                # Within the heading jitter and the pitch: a turn about the world's vertical is
                # not quite one about a tilted camera's own axis.
                assert Rotation.from_matrix(d[:3, :3]).magnitude() < np.radians(8)
                checked += 1
    assert checked > 0


def test_grid_scan_poses_from_move_pointers(exact_world):
    seq = open_sequence(exact_world / "grid_1")
    est = estimate_poses(seq, "estimate", _policy())
    assert all(p is not None for p in est.poses)
    assert est.odometry_sources.get("registered", 0) > len(seq) // 2
    assert _ate(seq, est.poses) < 0.05


def test_a_grid_scan_registered_side_by_side_gives_the_same_poses_bit_for_bit(exact_world):
    seq = open_sequence(exact_world / "grid_1")
    with open3d_threads(1):
        one = estimate_poses(seq, "estimate", _policy(), workers=1)
        two = estimate_poses(seq, "estimate", _policy(), workers=2)
    assert all(np.array_equal(a, b) for a, b in zip(one.poses, two.poses, strict=True))
    assert one.odometry_sources == two.odometry_sources


def test_loop_checks_side_by_side_give_the_same_poses_and_spend_the_budget_in_order(
    exact_world, monkeypatch
):
    import mapping.slam as slam

    seq = open_sequence(exact_world / "trajectory_1")
    # Loosened so the short tour has loop candidates, some beyond ICP's reach (far).
    loops = slam.LoopSettings(min_gap_keyframes=2, radius_m=5.0, angle_deg=180.0, per_keyframe=3)
    far_loop, calls = slam._far_loop, []

    def recorded(policy, a, b, kept, odometry, settings, budget):
        calls.append((a, b, budget[0]))
        return far_loop(policy, a, b, kept, odometry, settings, budget)

    monkeypatch.setattr(slam, "_far_loop", recorded)
    runs = []
    with open3d_threads(1):
        for workers in (1, 2):
            calls.clear()
            runs.append((estimate_poses(seq, "estimate", _policy(), loops=loops, workers=workers),
                         list(calls)))  # fmt: skip
    (one, far_one), (two, far_two) = runs
    assert all(np.array_equal(a, b) for a, b in zip(one.poses, two.poses, strict=True))
    assert (one.loops_accepted, one.loops_rejected) == (two.loops_accepted, two.loops_rejected)
    assert one.loops_accepted > 0 and len(far_one) > loops.global_attempts
    assert far_one == far_two  # the same far candidates, in candidate order
    spent = [budget for _, _, budget in far_one]
    assert spent[: loops.global_attempts] == list(range(loops.global_attempts, 0, -1))
    assert set(spent[loops.global_attempts :]) == {0}


def test_in_order_keeps_the_order_asked_whatever_finishes_first():
    import threading
    import time

    names = set()

    def slow_first(x: int) -> int:
        names.add(threading.current_thread().name)
        time.sleep(0.05 if x == 0 else 0.0)
        return x * 10

    assert in_order(slow_first, range(6), workers=2) == [0, 10, 20, 30, 40, 50]
    assert any(n.startswith("ssod-register") for n in names)
    assert in_order(slow_first, [3], workers=2) == [30]


def test_a_loop_far_beyond_the_guess_is_found_by_global_registration(exact_world):
    from mapping.geometry import inverse
    from mapping.slam import FAR, LoopSettings, _far_loop, _near_loop

    seq = open_sequence(exact_world / "trajectory_1")
    policy = _policy()
    a, b = 12, 10
    kept = {i: policy.rgbd.prepare(seq.frame(i)) for i in (a, b)}
    # Odometry 1 m and 23 degrees off: beyond ICP's reach from the guess.
    drift = make_T(Rotation.from_rotvec([0, 0.4, 0]).as_matrix(), [0.9, 0.0, -0.5])
    odometry = {a: seq.pose(a) @ drift, b: seq.pose(b)}
    settings = LoopSettings(max_correction_m=2.0)
    assert _near_loop(policy, a, b, kept, odometry, settings) is FAR
    edge = _far_loop(policy, a, b, kept, odometry, settings, budget=[1])
    assert edge is not None and edge.kind == "loop"
    d = inverse(inverse(seq.pose(b)) @ seq.pose(a)) @ edge.T_i_j
    assert np.linalg.norm(d[:3, 3]) < 0.03
    assert _far_loop(policy, a, b, kept, odometry, settings, budget=[0]) is None


def test_a_policy_serves_two_sequences_in_turn(exact_world):
    seq = open_sequence(exact_world / "trajectory_1")
    policy = _policy()
    first = estimate_poses(seq, "estimate", policy)
    second = estimate_poses(seq, "estimate", policy)
    assert len(first.poses) == len(second.poses) == len(seq)


def test_a_grid_scan_split_in_two_places_its_larger_part(tiny_world):
    seq = open_sequence(tiny_world / "grid_1")
    # The first position (12 views) loses every link to the other two.
    adjacency = {
        i: tuple(n for n in links if (i < 12) == (n.index < 12))
        for i, links in seq.adjacency.items()
    }
    est = estimate_poses(dataclasses.replace(seq, adjacency=adjacency), "estimate", _policy())
    assert all(est.poses[i] is not None for i in range(12, len(seq)))
    assert all(est.poses[i] is None for i in range(12))
    assert len(est.lost_frames) == 12


def test_refine_needs_given_poses(tiny_world):
    from mapping.errors import InputError

    seq = open_sequence(tiny_world / "trajectory_1")
    bare = dataclasses.replace(
        seq, records=[dataclasses.replace(r, T_world_cam=None) for r in seq.records]
    )
    with pytest.raises(InputError, match="needs given poses"):
        estimate_poses(bare, "refine", _policy())
