from __future__ import annotations

import gtsam
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from mapping.geometry import inverse, make_T, transform_points
from mapping.posegraph import (
    PoseEdge,
    T_from_pose3,
    edge_noise,
    gtsam_covariance_from_open3d,
    optimize,
    outlier_loops,
    pose3_from_T,
    reject_outlier_loops,
)

ODOMETRY_SIGMAS = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)


def hexagon() -> dict[int, np.ndarray]:
    """Six ground-truth poses around a 2 m circle, facing along it, with some roll and height."""
    poses = {}
    for k in range(6):
        theta = k * np.pi / 3
        R = Rotation.from_euler("zyx", [theta + np.pi / 2, 0.1 * np.sin(theta), 0.05 * k])
        xyz = [2 * np.cos(theta), 2 * np.sin(theta), 0.1 * np.sin(2 * theta)]
        poses[k] = make_T(R.as_matrix(), xyz)
    return poses


def exp(xi: np.ndarray) -> np.ndarray:
    """GTSAM's exponential map of ``(ω, v)`` as a 4x4 transform."""
    return T_from_pose3(gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)))


def relative(truth: dict[int, np.ndarray], i: int, j: int) -> np.ndarray:
    return inverse(truth[i]) @ truth[j]


def odometry_edges(truth: dict[int, np.ndarray]) -> list[PoseEdge]:
    """Exact odometry round the hexagon plus the loop closing it, 5 -> 0."""
    edges = [
        PoseEdge(k, k + 1, relative(truth, k, k + 1), sigmas=ODOMETRY_SIGMAS) for k in range(5)
    ]
    edges.append(PoseEdge(5, 0, relative(truth, 5, 0), sigmas=ODOMETRY_SIGMAS, kind="loop"))
    return edges


def drifted(truth: dict[int, np.ndarray], seed: int = 0) -> dict[int, np.ndarray]:
    """Dead reckoning with noise and a steady drift on each step; node 0 starts at the truth."""
    rng = np.random.default_rng(seed)
    drift = np.array([0.0, 0.0, 0.03, 0.02, 0.0, 0.0])
    poses = {0: truth[0].copy()}
    for k in range(1, 6):
        noise = np.concatenate([rng.normal(0, 0.02, 3), rng.normal(0, 0.05, 3)])
        poses[k] = poses[k - 1] @ relative(truth, k - 1, k) @ exp(drift + noise)
    return poses


def pose_errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Rotation angle (rad) and translation distance (m) between two poses."""
    d = inverse(a) @ b
    angle = np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0))
    return float(angle), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def max_error(got: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> float:
    return max(max(pose_errors(got[k], truth[k])) for k in truth)


def wrong_loop(truth: dict[int, np.ndarray]) -> PoseEdge:
    """A false loop 0 -> 3: the truth off by 0.3 rad and 0.8 m."""
    bad = relative(truth, 0, 3) @ exp([0.1, -0.2, 0.2, 0.8, 0.3, -0.2])
    return PoseEdge(0, 3, bad, sigmas=ODOMETRY_SIGMAS, kind="loop")


def test_hexagon_recovers_ground_truth():
    truth = hexagon()
    initial = drifted(truth)
    assert max_error(initial, truth) > 0.1
    result = optimize(initial, odometry_edges(truth), fixed=0)
    assert max_error(result.poses, truth) < 1e-4
    assert result.error_after < result.error_before
    assert result.error_after < 1e-8
    assert max(result.edge_residuals.values()) < 1e-3
    assert result.log_line().startswith("pose graph: 6 nodes, 6 edges (1 loops), error ")


# A kernel bounds a false loop's pull, it does not remove it: at r sigmas Cauchy still pulls with
# about k²/r sigmas (here ~1 mm of bend), Huber with k sigmas (~6 cm): hence the two tolerances,
# against ~0.7 without a kernel. Rejecting the flagged loop and re-solving removes the rest.
@pytest.mark.parametrize("kernel, tolerance", [("cauchy", 5e-3), ("huber", 0.1)])
def test_robust_kernel_survives_and_flags_a_wrong_loop(kernel: str, tolerance: float):
    truth = hexagon()
    initial = drifted(truth)
    edges = odometry_edges(truth) + [wrong_loop(truth)]

    plain = optimize(initial, [PoseEdge(**{**vars(e), "robust": False}) for e in edges])
    assert max_error(plain.poses, truth) > 0.05  # without the kernel the false loop bends the ring

    result = optimize(initial, edges, robust_kernel=kernel)
    assert max_error(result.poses, truth) < tolerance
    assert result.edge_residuals[(0, 3)] > 20
    assert max(r for key, r in result.edge_residuals.items() if key != (0, 3)) < 1.0

    assert [(e.i, e.j) for e in outlier_loops(result, edges, threshold=5.0)] == [(0, 3)]
    kept = reject_outlier_loops(result, edges, threshold=5.0)
    assert [(e.i, e.j) for e in kept] == [(e.i, e.j) for e in odometry_edges(truth)]
    assert max_error(optimize(initial, kept).poses, truth) < 1e-4


def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def direct_covariance(T_i_j: np.ndarray, points_j: np.ndarray) -> np.ndarray:
    """Inverse Gauss–Newton Hessian of ``q - T_i_j·Exp(ξ)·p`` in ξ, by central differences at 0.

    This is the residual a ``BetweenFactorPose3`` on ``T_i_j`` perturbs: node j's pose in node
    i's frame, moved on the right.
    """
    points_i = transform_points(T_i_j, points_j)

    def residual(xi: np.ndarray) -> np.ndarray:
        return (points_i - transform_points(T_i_j @ exp(xi), points_j)).ravel()

    h = 1e-6
    J = np.stack(
        [(residual(h * e) - residual(-h * e)) / (2 * h) for e in np.eye(6)],
        axis=1,
    )
    return np.linalg.inv(J.T @ J)


def test_open3d_information_carried_into_gtsam_matches_direct_covariance():
    rng = np.random.default_rng(3)
    # Frame j's points: an anisotropic blob well off the origin, so the adjoint's coupling of
    # rotation and translation matters.
    points_j = rng.uniform([-2.0, -0.3, 1.0], [2.0, 0.3, 4.0], size=(300, 3))
    T_i_j = make_T(Rotation.from_rotvec([0.4, -0.7, 1.1]).as_matrix(), [1.5, -2.0, 0.7])
    source, target = cloud(points_j), cloud(transform_points(T_i_j, points_j))
    max_dist = 1e-4
    fitness = o3d.pipelines.registration.evaluate_registration(source, target, max_dist, T_i_j)
    assert fitness.fitness == 1.0  # every point found its exact partner

    information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        source, target, max_dist, T_i_j
    )
    got = gtsam_covariance_from_open3d(information, T_i_j)
    want = direct_covariance(T_i_j, points_j)

    scale = np.abs(want).max()
    assert np.abs(got - want).max() / scale < 1e-4
    assert np.linalg.norm(got - want) / np.linalg.norm(want) < 1e-4
    np.testing.assert_allclose(np.linalg.eigvalsh(got), np.linalg.eigvalsh(want), rtol=1e-4)
    # Open3D's matrix taken as is would be wrong: the conversion is not a no-op.
    assert np.linalg.norm(np.linalg.inv(information) - want) / np.linalg.norm(want) > 0.1

    # And end to end: node i held, one edge with that information, GTSAM's marginal on node j
    # (right-perturbed, like the between error when T_world_i = I) is the same covariance.
    edge = PoseEdge(0, 1, T_i_j, information=information, kind="loop", robust=False)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    graph.add(gtsam.BetweenFactorPose3(0, 1, pose3_from_T(T_i_j), edge_noise(edge, "cauchy", 1)))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3())
    values.insert(1, pose3_from_T(T_i_j))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(1)
    assert np.linalg.norm(marginal - want) / np.linalg.norm(want) < 1e-4


def test_priors_mode_pulls_noisy_poses_into_consistency():
    truth = hexagon()
    rng = np.random.default_rng(7)
    prior_sigmas = (0.05, 0.05, 0.05, 0.1, 0.1, 0.1)
    noisy = {
        k: T @ exp(np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3)]))
        for k, T in truth.items()
    }
    tight = (1e-3,) * 6
    edges = [PoseEdge(e.i, e.j, e.T_i_j, sigmas=tight, kind=e.kind) for e in odometry_edges(truth)]
    result = optimize(noisy, edges, priors={k: (T, prior_sigmas) for k, T in noisy.items()})
    assert result.error_after < result.error_before

    def inconsistency(poses: dict[int, np.ndarray]) -> float:
        return max(max(pose_errors(inverse(poses[e.i]) @ poses[e.j], e.T_i_j)) for e in edges)

    assert inconsistency(noisy) > 0.05
    assert inconsistency(result.poses) < 0.01 * inconsistency(noisy)
    mean_error = {
        name: np.mean([pose_errors(p[k], truth[k])[1] for k in truth])
        for name, p in (("noisy", noisy), ("result", result.poses))
    }
    assert mean_error["result"] < mean_error["noisy"]


def test_pose3_round_trip():
    rng = np.random.default_rng(1)
    for R in Rotation.random(20, random_state=1).as_matrix():
        T = make_T(R, rng.normal(size=3) * 5)
        np.testing.assert_allclose(T_from_pose3(pose3_from_T(T)), T, atol=1e-12)
        pose = pose3_from_T(T)
        assert pose3_from_T(T_from_pose3(pose)).equals(pose, 1e-12)
    with pytest.raises(ValueError):
        pose3_from_T(np.diag([1.0, 1.0, 2.0, 1.0]))


def test_bad_graphs_are_refused():
    truth = hexagon()
    with pytest.raises(ValueError, match="information or 6 sigmas"):
        PoseEdge(0, 1, relative(truth, 0, 1))
    with pytest.raises(ValueError, match="without initial poses"):
        optimize({0: truth[0]}, odometry_edges(truth)[:1])
    # Nodes 3..5 are joined to each other but not to the fixed node 0.
    edges = [e for e in odometry_edges(truth) if (e.i, e.j) not in ((2, 3), (5, 0))]
    with pytest.raises(ValueError, match=r"\[3, 4, 5\]"):
        optimize(truth, edges)
