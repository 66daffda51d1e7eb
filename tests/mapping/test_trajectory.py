from __future__ import annotations

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from mapping.errors import InputError
from mapping.geometry import inverse, make_T
from mapping.trajectory import (
    evaluate,
    plot_trajectories,
    read_tum_trajectory,
    write_kitti,
    write_tum,
)

N = 60


def ground_truth(n: int = N) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (10 Hz) and camera-to-world poses of a wandering, turning camera."""
    rng = np.random.default_rng(0)
    steps = rng.normal(scale=[0.08, 0.08, 0.01], size=(n, 3))
    positions = np.cumsum(steps, axis=0) + [1.0, 2.0, 1.2]
    turns = np.cumsum(rng.normal(scale=0.1, size=(n, 3)), axis=0)
    poses = np.stack(
        [make_T(Rotation.from_rotvec(r).as_matrix(), p) for r, p in zip(turns, positions)]
    )
    return 1000.0 + 0.1 * np.arange(n), poses


def noisy(poses: np.ndarray, seed: int = 1) -> np.ndarray:
    """``poses`` moved as a whole by a rigid offset, each perturbed by 1 cm and 0.5 degrees."""
    rng = np.random.default_rng(seed)
    offset = make_T(Rotation.from_euler("z", 20, degrees=True).as_matrix(), [0.5, -0.3, 0.2])
    out = []
    for T in poses:
        wobble = Rotation.from_rotvec(rng.normal(scale=np.radians(0.5), size=3)).as_matrix()
        out.append(offset @ make_T(wobble, rng.normal(scale=0.01, size=3)) @ T)
    return np.stack(out)


def umeyama_se3(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation minimising sum |ref - (R est + t)|^2 (Kabsch, no scale)."""
    mu_e, mu_r = est.mean(axis=0), ref.mean(axis=0)
    cov = (ref - mu_r).T @ (est - mu_e) / len(est)
    U, _, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    return R, mu_r - R @ mu_e


def rmse(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def test_evo_figures_agree_with_a_direct_computation():
    times, gt = ground_truth()
    est = list(noisy(gt))
    est[7] = None
    est[30] = np.full((4, 4), np.nan)
    est_times = times + np.random.default_rng(2).uniform(-0.004, 0.004, N)
    got = evaluate(est_times, est, times, gt)

    keep = [k for k in range(N) if k not in (7, 30)]
    E, G = np.stack([est[k] for k in keep]), gt[keep]
    R, t = umeyama_se3(E[:, :3, 3], G[:, :3, 3])
    ate = np.linalg.norm(G[:, :3, 3] - (E[:, :3, 3] @ R.T + t), axis=1)
    errors = [
        inverse(inverse(G[i]) @ G[i + 1]) @ (inverse(E[i]) @ E[i + 1]) for i in range(len(keep) - 1)
    ]
    rpe_t = [np.linalg.norm(e[:3, 3]) for e in errors]
    rpe_r = [np.degrees(Rotation.from_matrix(e[:3, :3]).magnitude()) for e in errors]
    path = np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1).sum()
    xy = G[:, :2, 3]

    assert got.matched == N - 2 and got.skipped == 2
    assert got.ate_rmse_m == pytest.approx(rmse(ate), abs=1e-9)
    assert got.ate_mean_m == pytest.approx(ate.mean(), abs=1e-9)
    assert got.ate_max_m == pytest.approx(ate.max(), abs=1e-9)
    assert got.rpe_trans_rmse_m == pytest.approx(rmse(rpe_t), abs=1e-9)
    assert got.rpe_rot_rmse_deg == pytest.approx(rmse(rpe_r), abs=1e-9)
    assert got.path_length_m == pytest.approx(path, abs=1e-9)
    assert got.ate_pct_path == pytest.approx(100 * rmse(ate) / path, abs=1e-9)
    assert got.extent_m == pytest.approx(np.linalg.norm(xy.max(0) - xy.min(0)), abs=1e-9)
    assert 0.005 < got.ate_rmse_m < 0.05


def test_a_constant_offset_vanishes_only_with_alignment():
    times, gt = ground_truth()
    offset = make_T(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.3, -0.2, 0.1])
    est = np.stack([offset @ T for T in gt])
    aligned = evaluate(times, est, times, gt, align="se3")
    assert aligned.ate_rmse_m < 1e-9 and aligned.ate_max_m < 1e-9
    assert aligned.rpe_trans_rmse_m < 1e-9 and aligned.rpe_rot_rmse_deg < 1e-6
    raw = evaluate(times, est, times, gt, align="none")
    assert raw.ate_rmse_m > 0.3
    assert raw.rpe_trans_rmse_m < 1e-9  # relative motion is untouched by a global offset

    shifted = gt.copy()
    shifted[:, :3, 3] += [0.3, -0.2, 0.1]
    assert evaluate(times, shifted, times, gt, align="none").ate_rmse_m == pytest.approx(
        np.linalg.norm([0.3, -0.2, 0.1]), abs=1e-12
    )


def test_sim3_alignment_removes_scale_and_se3_does_not():
    times, gt = ground_truth()
    scaled = gt.copy()
    scaled[:, :3, 3] *= 0.5
    assert evaluate(times, scaled, times, gt, align="sim3").ate_rmse_m < 1e-9
    assert evaluate(times, scaled, times, gt, align="se3").ate_rmse_m > 0.05


def test_evaluation_refuses_too_few_matches_and_unknown_alignments():
    times, gt = ground_truth()
    with pytest.raises(ValueError, match="matched"):
        evaluate(times[:2], gt[:2], times, gt)
    with pytest.raises(ValueError, match="matching timestamps"):
        evaluate(times + 50.0, gt, times, gt)
    with pytest.raises(ValueError, match="align"):
        evaluate(times, gt, times, gt, align="umeyama")


def test_tum_round_trip_is_exact_and_evo_reads_it(tmp_path):
    times, gt = ground_truth()
    poses = list(gt)
    poses[3] = None
    write_tum(tmp_path / "trajectory.tum", times, poses)
    read_times, read_poses = read_tum_trajectory(tmp_path / "trajectory.tum")
    keep = [k for k in range(N) if k != 3]
    np.testing.assert_array_equal(read_times, times[keep])
    np.testing.assert_array_equal(read_poses[:, :3, 3], gt[keep, :3, 3])
    np.testing.assert_allclose(read_poses, gt[keep], atol=1e-15, rtol=0)
    evo_trajectory = file_interface.read_tum_trajectory_file(str(tmp_path / "trajectory.tum"))
    np.testing.assert_array_equal(evo_trajectory.positions_xyz, gt[keep, :3, 3])
    assert [p.name for p in tmp_path.iterdir()] == ["trajectory.tum"]


def test_reading_a_bad_tum_line_names_it(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(InputError) as e:
        read_tum_trajectory(path)
    assert e.value.line == 3


def test_kitti_round_trip_is_exact_and_evo_reads_it(tmp_path):
    _, gt = ground_truth()
    write_kitti(tmp_path / "poses.txt", gt)
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "poses.txt").reshape(-1, 3, 4), gt[:, :3])
    path = file_interface.read_kitti_poses_file(str(tmp_path / "poses.txt"))
    np.testing.assert_allclose(np.stack(path.poses_se3), gt, atol=1e-15, rtol=0)
    with pytest.raises(ValueError, match="pose 1"):
        write_kitti(tmp_path / "gaps.txt", [gt[0], None])
    assert not (tmp_path / "gaps.txt").exists()


def test_the_plot_is_a_png(tmp_path):
    _, gt = ground_truth()
    est = list(noisy(gt))
    est[5] = None
    plot_trajectories(tmp_path / "trajectory.png", est, gt, title="tour")
    plot_trajectories(tmp_path / "alone.png", est)
    for name in ("trajectory.png", "alone.png"):
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alone.png", "trajectory.png"]
