"""A GTSAM pose graph over camera poses: odometry and loop-closure edges, robust loops, LM.

The steps follow GTSAM's canonical ``Pose3`` example: noise models, factors, initial values,
Levenberg–Marquardt, error before and after.

Conventions (see ``mapping.frame``): a node's pose is ``T_world_node``, a 4x4 float64 rigid
transform; an edge's ``T_i_j = inv(T_world_i) @ T_world_j`` maps node j's coordinates into node
i's. GTSAM's ``Pose3`` tangent vectors, sigmas and 6x6 matrices are rotation first, ``(ω, v)``:
three rotation components (rad) then three translation components (m), for a perturbation on
the right, ``T · Exp(ξ)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from mapping.geometry import rigidity_problem

KINDS = ("odometry", "loop")
ROBUST_KERNELS = ("cauchy", "huber")


def pose3_from_T(T: np.ndarray) -> gtsam.Pose3:
    """The GTSAM pose of a 4x4 rigid transform; raises ValueError on anything not rigid."""
    T = np.asarray(T, dtype=np.float64)
    problem = rigidity_problem(T)
    if problem is not None:
        raise ValueError(problem)
    return gtsam.Pose3(T)


def T_from_pose3(pose: gtsam.Pose3) -> np.ndarray:
    """The 4x4 float64 transform of a GTSAM pose."""
    return np.array(pose.matrix(), dtype=np.float64)


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class PoseEdge:
    """A relative-pose measurement between nodes ``i`` and ``j``.

    ``T_i_j`` (4x4) is the pose of node j in node i's frame, ``inv(T_world_i) @ T_world_j``.
    With Open3D, registering frame j's cloud (``source``) into frame i's cloud (``target``)
    gives ``T_i_j`` as the result's ``transformation``: a registration maps source into target.

    ``information`` (6x6) is in **Open3D's** convention, exactly as
    ``open3d.pipelines.registration.get_information_matrix_from_point_clouds(source_j, target_i,
    max_dist, T_i_j)`` returns it; it is carried into GTSAM by ``gtsam_information_from_open3d``.
    Where it is None, ``sigmas`` gives a diagonal noise in GTSAM's order: three rotation sigmas
    (rad) then three translation sigmas (m). ``kind`` is ``"odometry"`` or ``"loop"``;
    ``robust`` (default: True for loops, False otherwise) wraps the noise in an M-estimator.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray | None = None
    sigmas: tuple[float, ...] | None = None
    kind: str = "odometry"
    robust: bool | None = None

    def __post_init__(self) -> None:
        problem = rigidity_problem(self.T_i_j)
        if problem is not None:
            raise ValueError(f"edge {self.i}->{self.j}: {problem}")
        object.__setattr__(self, "T_i_j", _frozen(self.T_i_j))
        if self.information is not None:
            information = _frozen(self.information)
            if information.shape != (6, 6):
                raise ValueError(f"edge {self.i}->{self.j}: information is {information.shape}")
            object.__setattr__(self, "information", information)
        elif self.sigmas is None or len(self.sigmas) != 6:
            raise ValueError(f"edge {self.i}->{self.j}: needs a 6x6 information or 6 sigmas")
        else:
            object.__setattr__(self, "sigmas", tuple(float(s) for s in self.sigmas))
        if self.kind not in KINDS:
            raise ValueError(f"edge {self.i}->{self.j}: kind {self.kind!r} is not one of {KINDS}")
        if self.robust is None:
            object.__setattr__(self, "robust", self.kind == "loop")


def gtsam_information_from_open3d(information: np.ndarray, T_i_j: np.ndarray) -> np.ndarray:
    """Open3D's 6x6 registration information carried onto ``BetweenFactorPose3``'s error.

    Open3D builds its information from the target points ``q`` as ``Σ Gᵀ G`` with
    ``G = [-[q]ₓ | I]``: the Hessian for a perturbation applied on the left, in the target's
    frame, ``Exp(ξ_L) · T_i_j``. GTSAM's between error perturbs on the right,
    ``T_i_j · Exp(ξ_R)``, so ``ξ_L = Ad(T_i_j) ξ_R`` and the information becomes
    ``Ad(T_i_j)ᵀ · Λ_open3d · Ad(T_i_j)`` (both rotation first).
    """
    Ad = pose3_from_T(T_i_j).AdjointMap()
    Lam = Ad.T @ np.asarray(information, dtype=np.float64) @ Ad
    return 0.5 * (Lam + Lam.T)  # symmetric to rounding, so Cholesky-based models accept it


def gtsam_covariance_from_open3d(information: np.ndarray, T_i_j: np.ndarray) -> np.ndarray:
    """The 6x6 covariance (rad², m², rotation first) on ``BetweenFactorPose3``'s error.

    Equals ``Ad(T_i_j)⁻¹ · Λ_open3d⁻¹ · Ad(T_i_j)⁻ᵀ``; ``information`` must be positive
    definite (a registration on degenerate geometry, e.g. one plane, is not).
    """
    Sigma = np.linalg.inv(gtsam_information_from_open3d(information, T_i_j))
    return 0.5 * (Sigma + Sigma.T)


def gaussian_noise(edge: PoseEdge) -> gtsam.noiseModel.Base:
    """The edge's Gaussian noise model, without any robust kernel."""
    if edge.information is not None:
        return gtsam.noiseModel.Gaussian.Information(
            gtsam_information_from_open3d(edge.information, edge.T_i_j)
        )
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(edge.sigmas, dtype=np.float64))


def robust_estimator(kernel: str, width: float) -> gtsam.noiseModel.mEstimator.Base:
    """GTSAM's M-estimator ``kernel`` with ``width`` in whitened units (sigmas)."""
    if kernel == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(width)
    if kernel == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(width)
    raise ValueError(f"robust kernel {kernel!r} is not one of {ROBUST_KERNELS}")


def edge_noise(edge: PoseEdge, kernel: str, width: float) -> gtsam.noiseModel.Base:
    """The noise model the optimiser uses for ``edge``: robust where the edge asks for it."""
    gaussian = gaussian_noise(edge)
    if not edge.robust:
        return gaussian
    return gtsam.noiseModel.Robust.Create(robust_estimator(kernel, width), gaussian)


@dataclass(frozen=True)
class PoseGraphResult:
    """The optimised graph.

    ``poses`` maps node ids to optimised ``T_world_node`` (4x4). ``error_before`` and
    ``error_after`` are GTSAM's ``graph.error`` (half the sum of squared whitened residuals,
    robust losses for robust edges) at the initial and optimised values. ``edge_residuals``
    maps ``(i, j)`` to the edge's whitened residual norm after optimisation under its Gaussian
    model (Mahalanobis distance in sigmas, kernel not applied, so an outlier loop shows large);
    where several edges join the same ``(i, j)``, the largest is kept.
    """

    poses: dict[int, np.ndarray]
    error_before: float
    error_after: float
    iterations: int
    edge_residuals: dict[tuple[int, int], float] = field(default_factory=dict)
    edge_count: int = 0
    loop_count: int = 0

    def log_line(self) -> str:
        """A one-line summary for logs."""
        return (
            f"pose graph: {len(self.poses)} nodes, {self.edge_count} edges "
            f"({self.loop_count} loops), error {self.error_before:.6g} → "
            f"{self.error_after:.6g} in {self.iterations} iterations"
        )


def component_roots(nodes, edges) -> dict[int, int]:
    """Each node's component, named by a representative node (union-find over the edges)."""
    parent = {n: n for n in nodes}

    def root(n: int) -> int:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for edge in edges:
        parent[root(edge.i)] = root(edge.j)
    return {n: root(n) for n in nodes}


def unanchored_nodes(nodes: list[int], edges: list[PoseEdge], anchors: set[int]) -> list[int]:
    """Nodes in a connected component of the graph that holds no anchored node."""
    roots = component_roots(nodes, edges)
    anchored_roots = {roots[n] for n in anchors}
    return sorted(n for n in nodes if roots[n] not in anchored_roots)


def optimize(
    initial: dict[int, np.ndarray],
    edges: list[PoseEdge],
    *,
    fixed: int | None = None,
    prior_sigmas: tuple[float, ...] = (1e-6,) * 6,
    priors: dict[int, tuple[np.ndarray, tuple[float, ...]]] | None = None,
    robust_kernel: str = "cauchy",
    kernel_width: float = 1.0,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-8,
) -> PoseGraphResult:
    """Optimise node poses ``T_world_node`` over relative-pose ``edges`` with LM.

    ``initial`` maps node ids (non-negative ints) to initial ``T_world_node`` (4x4). The gauge is
    fixed by a prior with ``prior_sigmas`` (rad x3, m x3) at node ``fixed``'s initial pose; where
    ``fixed`` is None it is the smallest node id, unless ``priors`` are given. ``priors`` maps
    node ids to ``(T_world_node, sigmas)``: the refine mode, where given noisy poses act as
    priors and the edges pull them into consistency; with ``priors`` and no ``fixed``, only the
    priors hold the gauge. Edges with ``robust`` use ``robust_kernel`` (``"cauchy"`` or
    ``"huber"``) of ``kernel_width`` sigmas. Raises ValueError on unknown nodes or a connected
    component that nothing anchors.
    """
    priors = priors or {}
    if fixed is None and not priors:
        fixed = min(initial)
    anchors = set(priors) | ({fixed} if fixed is not None else set())
    unknown = {n for e in edges for n in (e.i, e.j)} | anchors
    unknown -= set(initial)
    if unknown:
        raise ValueError(f"edges or priors name nodes without initial poses: {sorted(unknown)}")
    loose = unanchored_nodes(list(initial), edges, anchors)
    if loose:
        raise ValueError(f"nodes joined to no prior or fixed node: {loose}")

    graph = gtsam.NonlinearFactorGraph()
    if fixed is not None:
        graph.add(
            gtsam.PriorFactorPose3(
                fixed,
                pose3_from_T(initial[fixed]),
                gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior_sigmas, dtype=np.float64)),
            )
        )
    for node, (T_world_node, sigmas) in priors.items():
        graph.add(
            gtsam.PriorFactorPose3(
                node,
                pose3_from_T(T_world_node),
                gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64)),
            )
        )
    for edge in edges:
        graph.add(
            gtsam.BetweenFactorPose3(
                edge.i,
                edge.j,
                pose3_from_T(edge.T_i_j),
                edge_noise(edge, robust_kernel, kernel_width),
            )
        )

    values = gtsam.Values()
    for node, T_world_node in initial.items():
        values.insert(node, pose3_from_T(T_world_node))

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    solved = optimizer.optimize()

    return PoseGraphResult(
        poses={node: T_from_pose3(solved.atPose3(node)) for node in initial},
        error_before=float(graph.error(values)),
        error_after=float(graph.error(solved)),
        iterations=int(optimizer.iterations()),
        edge_residuals=edge_residuals(edges, solved),
        edge_count=len(edges),
        loop_count=sum(e.kind == "loop" for e in edges),
    )


def edge_residuals(edges: list[PoseEdge], values: gtsam.Values) -> dict[tuple[int, int], float]:
    """Each edge's whitened residual norm (sigmas) at ``values``, under its Gaussian model."""
    out: dict[tuple[int, int], float] = {}
    for edge in edges:
        factor = gtsam.BetweenFactorPose3(
            edge.i, edge.j, pose3_from_T(edge.T_i_j), gaussian_noise(edge)
        )
        # A Gaussian factor's error is half the squared whitened norm.
        residual = float(np.sqrt(2.0 * factor.error(values)))
        out[(edge.i, edge.j)] = max(residual, out.get((edge.i, edge.j), 0.0))
    return out


def outlier_loops(
    result: PoseGraphResult, edges: list[PoseEdge], threshold: float
) -> list[PoseEdge]:
    """The loop edges whose residual in ``result`` exceeds ``threshold`` sigmas.

    Meant after a robust solve, where a wrong loop cannot drag the graph far and so keeps a
    large residual. For a 6-dof Gaussian residual, 99% of inliers lie under about 4.1 sigmas.
    """
    return [e for e in edges if e.kind == "loop" and result.edge_residuals[(e.i, e.j)] > threshold]


def reject_outlier_loops(
    result: PoseGraphResult, edges: list[PoseEdge], threshold: float
) -> list[PoseEdge]:
    """``edges`` without ``outlier_loops(result, edges, threshold)``, ready to re-optimise."""
    rejected = {id(e) for e in outlier_loops(result, edges, threshold)}
    return [e for e in edges if id(e) not in rejected]
