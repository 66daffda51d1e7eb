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


def test_grid_loop_candidates_are_near_aligned_pairs_no_move_joins():
    from mapping.slam import LoopSettings, _grid_loop_candidates

    poses = {i: make_T(np.eye(3), [0.3 * i, 0.0, 0.0]) for i in range(4)}
    poses[4] = make_T(Rotation.from_euler("y", 90, degrees=True).as_matrix(), [0.3, 0.0, 0.0])
    moves = {(0, 1), (1, 2), (2, 3), (1, 4)}
    near = LoopSettings(radius_m=1.0, angle_deg=40.0, grid_per_frame=1)
    assert _grid_loop_candidates(poses, moves, near) == [(2, 0), (3, 1)]  # 4 looks away
    two = dataclasses.replace(near, grid_per_frame=2)
    assert _grid_loop_candidates(poses, moves, two) == [(2, 0), (3, 1), (3, 0)]
    assert _grid_loop_candidates(poses, moves, dataclasses.replace(two, radius_m=0.7)) == [
        (2, 0),
        (3, 1),
    ]


def test_grid_loops_pull_back_the_drift_of_biased_moves(exact_world, monkeypatch):
    import mapping.slam as slam

    seq = open_sequence(exact_world / "grid_1")
    move_edge = slam._move_edge
    bias = make_T(np.eye(3), [0.05, 0.0, 0.0])

    def biased(*args, **kwargs):  # every registered move 5 cm off sideways: drift
        edge = move_edge(*args, **kwargs)
        if edge.kind != "odometry":
            return edge
        return dataclasses.replace(edge, T_i_j=edge.T_i_j @ bias)

    monkeypatch.setattr(slam, "_move_edge", biased)
    loops, none = slam.LoopSettings(grid_per_frame=2), slam.LoopSettings(grid_per_frame=0)
    every = slam.GraphSettings(place_tolerance_m=None)  # every frame keeps its pose: loops alone
    with open3d_threads(1):
        moves_only = estimate_poses(seq, "estimate", _policy(), every, none)
        one, two = (estimate_poses(seq, "estimate", _policy(), every, loops, workers=w)
                    for w in (1, 2))  # fmt: skip
    assert moves_only.lost_frames == one.lost_frames == []
    assert moves_only.loops_accepted == 0 and one.loops_accepted > 0
    assert all(np.array_equal(a, b) for a, b in zip(one.poses, two.poses, strict=True))
    assert (one.loops_accepted, one.loops_rejected) == (two.loops_accepted, two.loops_rejected)
    before, after = _ate(seq, moves_only.poses), _ate(seq, one.poses)
    assert after < 0.8 * before, (before, after)


def test_frames_off_their_place_are_the_ones_far_from_its_median():
    from mapping.slam import _off_their_place

    def at(x, z):
        return make_T(np.eye(3), [x, 0.0, z])

    here = {k: at(0.002 * k, 0.0) for k in range(6)} | {6: at(0.12, 0.0)}
    assert _off_their_place(here, [list(range(7))], 0.1) == {6}
    assert _off_their_place(here, [list(range(7))], 0.2) == set()
    assert _off_their_place(here, [list(range(7))], None) == set()
    # A camera 0.15 m off the turning axis: its headings on a circle, one frame 0.6 m away.
    angles = np.radians(np.arange(0, 360, 30))
    circle = {k: at(0.15 * np.cos(a), 0.15 * np.sin(a)) for k, a in enumerate(angles)}
    circle[5] = at(0.75, 0.0)
    assert _off_their_place(circle, [list(range(12))], 0.1) == {5}
    assert _off_their_place(circle | {20: at(5.0, 5.0)}, [[20, 21]], 0.1) == set()  # too few
    three = {30: at(0.0, 0.0), 31: at(0.01, 0.0), 32: at(0.4, 0.0)}
    assert _off_their_place(three, [[30, 31, 32]], 0.1) == {32}
    assert _off_their_place(three, [[30, 32]], 0.1) == set()  # two cannot outvote each other


def test_a_frame_hung_on_one_wrong_registration_loses_its_pose(exact_world, monkeypatch):
    import mapping.slam as slam
    from mapping import posegraph

    seq = open_sequence(exact_world / "grid_1")
    frame = 7
    cw = next(link.index for link in seq.adjacency[frame] if link.move == "rotate_cw")
    move_edge, shift = slam._move_edge, make_T(np.eye(3), [0.4, 0.0, 0.0])

    def hung(policy, prepared, a, b, nominal, graph, clouds=None):
        edge = move_edge(policy, prepared, a, b, nominal, graph, clouds)
        if frame not in (a, b):
            return edge
        if cw in (a, b):  # the one move registered, 40 cm wrong
            assert edge.kind == "odometry"
            return dataclasses.replace(edge, T_i_j=edge.T_i_j @ shift)
        loose = (0.1, 0.1, 0.1, 0.25, 0.25, 0.25)  # every other move failed: nominal
        return posegraph.PoseEdge(i=a, j=b, T_i_j=nominal, sigmas=loose, kind="loop", robust=True)

    monkeypatch.setattr(slam, "_move_edge", hung)
    never = slam.GraphSettings(place_tolerance_m=None)
    with open3d_threads(1):
        trusted, checked = (estimate_poses(seq, "estimate", _policy(), graph=g)
                            for g in (never, slam.GraphSettings()))  # fmt: skip
    apart = np.linalg.norm(trusted.poses[frame][:3, 3] - trusted.poses[cw][:3, 3])
    assert apart > 0.3 and frame not in trusted.lost_frames  # nothing contradicts it
    assert checked.poses[frame] is None and checked.lost_frames == [frame]
    assert checked.odometry_sources["off_place"] == 1
    assert _ate(seq, checked.poses) < 0.05  # the other frames, where they were
