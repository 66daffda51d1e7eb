"""Poses for every frame: odometry, keyframes, verified loop closures and a GTSAM pose graph.

``estimate_poses`` is the thin core the mapping stage calls; it reads frames one at a time
(keeping only small keyframe images) and returns a ``PoseEstimate``. Modes:

- ``gt``: the sequence's own poses;
- ``estimate``: from scratch (the first frame at the identity);
- ``refine``: the given (noisy) poses are the initial values' anchor and priors on every
  keyframe; odometry and loops are measured as for ``estimate`` and the same graph refines them.
"""

from __future__ import annotations

import functools
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from evo.core.geometry import umeyama_alignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mapping import posegraph
from mapping.align import align_maps
from mapping.errors import InputError
from mapping.geometry import inverse, motion_size, orthonormalized
from mapping.odometry import OdometryPolicy, PreparedFrame, coarse_icp, prepared_cloud
from mapping.sequence import Sequence

MODES = ("gt", "estimate", "refine")


@dataclass(frozen=True)
class LoopSettings:
    """Loop-closure candidates and their verification (distances in m, angles in degrees);
    ``grid_per_frame``: a grid scan's loop checks per frame (0: its moves only)."""

    radius_m: float = 1.0
    angle_deg: float = 40.0
    min_gap_keyframes: int = 20
    per_keyframe: int = 2
    min_fitness: float = 0.6
    icp_min_fitness: float = 0.5
    icp_relative_change: float = 1e-4
    global_attempts: int = 3
    max_correction_m: float = 0.75
    point_sigma_m: float = 1.0
    grid_per_frame: int = 2


@dataclass(frozen=True)
class GraphSettings:
    """Keyframe selection, the noise of odometry edges between keyframes, and how far a grid
    scan's frame may lie from its place (m, or 3x the place's median spread where larger; None:
    no check)."""

    keyframe_translation_m: float = 0.15
    keyframe_rotation_deg: float = 10.0
    odometry_sigmas: tuple[float, ...] = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)
    refine_prior_sigmas: tuple[float, ...] = (0.05, 0.05, 0.05, 0.1, 0.1, 0.1)
    robust_kernel: str = "cauchy"
    kernel_width: float = 1.0
    place_tolerance_m: float | None = 0.1


@dataclass
class PoseEstimate:
    """``T_world_cam`` per frame (None where none could be given) and what it took."""

    poses: list[np.ndarray | None]
    mode: str
    keyframes: list[int] = field(default_factory=list)
    loops_accepted: int = 0
    loops_rejected: int = 0
    lost_frames: list[int] = field(default_factory=list)
    odometry_sources: dict[str, int] = field(default_factory=dict)
    graph_log: str = ""
    seconds: dict[str, float] = field(default_factory=dict)  # odometry, loops, graph


def estimate_poses(
    seq: Sequence,
    mode: str,
    policy: OdometryPolicy | None = None,
    graph: GraphSettings = GraphSettings(),
    loops: LoopSettings = LoopSettings(),
    progress: Callable[[int, int], None] | None = None,
    workers: int = 1,
) -> PoseEstimate:
    """Poses of every frame of ``seq`` by ``mode`` (see the module docstring); ``workers``
    threads register independent pairs at once (a grid scan's moves, a tour's local edges and
    its loop checks from odometry's guess)."""
    if mode not in MODES:
        raise ValueError(f"unknown pose mode {mode!r}; use one of {', '.join(MODES)}")
    if mode == "gt":
        return PoseEstimate([seq.pose(i) for i in range(len(seq))], mode)
    if policy is None:
        raise ValueError("estimate and refine need an odometry policy")
    if mode == "refine" and not seq.has_poses:
        raise InputError(seq.path, "--poses refine needs given poses, and this sequence has none")
    if is_grid_scan(seq):  # in refine mode the given poses only place the scan (see below)
        estimate = estimate_grid_poses(seq, policy, graph, progress, workers, loops)
        return estimate if mode == "estimate" else _in_given_frame(seq, estimate)
    clock = time.perf_counter()
    odometry, keyframes, kept, sources, lost = _odometry(seq, mode, policy, graph, progress)
    seconds = {"odometry": time.perf_counter() - clock}
    clock = time.perf_counter()
    candidates = _loop_candidates(odometry, keyframes, loops)
    edges = _odometry_edges(odometry, keyframes, graph)
    edges += _local_edges(policy, keyframes, kept, odometry, loops, workers)
    accepted, rejected = [], 0
    budget = [loops.global_attempts]
    # A keyframe meets several candidates in a row (the later one's nearest earlier ones): its
    # ICP cloud is made once while it is in use.
    clouds = functools.lru_cache(maxsize=64)(prepared_cloud)

    def near(pair: tuple[int, int]):
        return _near_loop(policy, keyframes[pair[0]], keyframes[pair[1]], kept, odometry, loops,
                          clouds)  # fmt: skip

    # The global registrations' budget goes to the first far candidates, in candidate order.
    for (i, j), found in zip(candidates, in_order(near, candidates, workers)):
        edge = (
            _far_loop(policy, keyframes[i], keyframes[j], kept, odometry, loops, budget)
            if found is FAR
            else found
        )
        if edge is None:
            rejected += 1
        else:
            accepted.append(edge)
    seconds["loops"] = time.perf_counter() - clock
    clock = time.perf_counter()
    priors = None
    if mode == "refine":
        given = [seq.pose(k) for k in keyframes]
        priors = {
            k: (g, graph.refine_prior_sigmas) for k, g in zip(keyframes, given) if g is not None
        }
    initial = {k: odometry[k] for k in keyframes}
    anchor = None if priors else keyframes[0]
    result = _optimised(initial, edges + accepted, anchor, graph, priors)
    outliers = posegraph.outlier_loops(result, edges + accepted, threshold=5.0)
    if outliers:  # a robust kernel bends the graph a little even for a wrong loop: drop them
        rejected += len(outliers)
        accepted = [e for e in accepted if e not in outliers]
        result = _optimised(initial, edges + accepted, anchor, graph, priors)
    poses = _follow_keyframes(odometry, keyframes, result.poses)
    seconds["graph"] = time.perf_counter() - clock
    return PoseEstimate(
        poses=poses,
        mode=mode,
        keyframes=keyframes,
        loops_accepted=len(accepted),
        loops_rejected=rejected,
        lost_frames=lost,
        odometry_sources=dict(sources),
        graph_log=result.log_line(),
        seconds=seconds,
    )


def _odometry(seq, mode, policy, graph, progress):
    """Chained odometry ``T_world_cam`` per frame, keyframes, their small images, sources, lost."""
    odometry: list[np.ndarray] = []
    keyframes: list[int] = []
    kept: dict[int, PreparedFrame] = {}
    sources: Counter = Counter()
    lost: list[int] = []
    policy.reset()
    given = [seq.pose(i) for i in range(len(seq))] if mode == "refine" else []
    start = next((p for p in given if p is not None), np.eye(4))
    for i, frame in enumerate(seq):
        # Given poses are not used as motion guesses: per-frame noise in them would only mislead
        # the registration; they enter the graph as priors.
        step = policy.step(frame)
        if step is None:
            odometry.append(np.array(start, dtype=np.float64))
        else:
            odometry.append(orthonormalized(odometry[-1] @ step.T_target_source))
            sources[step.source] += 1
            if step.lost:
                lost.append(i)
        if not keyframes or _moved(odometry[keyframes[-1]], odometry[-1], graph):
            keyframes.append(i)
            kept[i] = policy.last_prepared
            policy.make_reference()
        if progress:
            progress(i + 1, len(seq))
    return odometry, keyframes, kept, sources, lost


def _moved(T_a: np.ndarray, T_b: np.ndarray, graph: GraphSettings) -> bool:
    delta = inverse(T_a) @ T_b
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return (
        np.linalg.norm(delta[:3, 3]) > graph.keyframe_translation_m
        or angle > graph.keyframe_rotation_deg
    )


def _loop_candidates(odometry, keyframes, loops: LoopSettings) -> list[tuple[int, int]]:
    """Pairs (later, earlier) of keyframe list positions: near in place and view, far in time."""
    centres = np.array([odometry[k][:3, 3] for k in keyframes])
    views = np.array([odometry[k][:3, 2] for k in keyframes])
    out = []
    for a in range(len(keyframes)):
        earlier = np.arange(0, max(0, a - loops.min_gap_keyframes + 1))
        if not len(earlier):
            continue
        dist = np.linalg.norm(centres[earlier] - centres[a], axis=1)
        angle = np.degrees(np.arccos(np.clip(views[earlier] @ views[a], -1, 1)))
        ok = earlier[(dist < loops.radius_m) & (angle < loops.angle_deg)]
        for b in ok[np.argsort(np.linalg.norm(centres[ok] - centres[a], axis=1))][
            : loops.per_keyframe
        ]:
            out.append((a, int(b)))
    return out


def _odometry_edges(odometry, keyframes, graph: GraphSettings) -> list[posegraph.PoseEdge]:
    return [
        posegraph.PoseEdge(
            i=a,
            j=b,
            T_i_j=inverse(odometry[a]) @ odometry[b],
            sigmas=graph.odometry_sigmas,
            kind="odometry",
        )
        for a, b in zip(keyframes[:-1], keyframes[1:])
    ]


def _local_edges(policy, keyframes, kept, odometry, loops: LoopSettings, workers: int = 1):
    """Edges from each keyframe to the ones 2 and 3 before it, where registration holds.

    Chained odometry is a random walk: during a turn in place, keyframes 10 degrees apart
    still overlap with those two or three back, and tying them damps the walk.
    """

    def edge(pair: tuple[int, int]) -> posegraph.PoseEdge | None:
        b, a = pair
        guess = inverse(odometry[b]) @ odometry[a]
        step = _best_registration(policy, kept[a], kept[b], guess)
        if (
            step is None
            or step.fitness < loops.min_fitness
            or not _agree(step.T_target_source, guess, 0.1, 5.0)
        ):
            return None
        return _weighted_edge(policy, a, b, kept[a], kept[b], step.T_target_source, loops,
                              kind="odometry", robust=True)  # fmt: skip

    pairs = [(keyframes[n - back], a) for n, a in enumerate(keyframes) for back in (2, 3)
             if n - back >= 0]  # fmt: skip
    return [e for e in in_order(edge, pairs, workers) if e is not None]


def in_order(fn: Callable, items: Iterable, workers: int) -> list:
    """``[fn(x) for x in items]``, computed by ``workers`` threads at once where more than one.

    Open3D's registrations (ICP, RGB-D odometry and its information matrix) let go of the
    interpreter and keep no state between calls; with Open3D held to one thread
    (`mapping.pose_threads`) pairs registered side by side give the bits they give one after
    another, in the order asked. (Normal estimation holds the interpreter: clouds are made in
    turn.)
    """
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ssod-register") as pool:
        return list(pool.map(fn, items))


FAR = object()  # _near_loop's answer for a candidate beyond ICP's reach from odometry's guess


def _near_loop(policy: OdometryPolicy, a: int, b: int, kept, odometry, loops: LoopSettings,
               clouds: Callable = prepared_cloud):  # fmt: skip
    """The loop edge b -> a from odometry's guess, None where registration refutes it, ``FAR``
    where ICP finds no overlap from the guess (a case for ``_far_loop``)."""
    prep_a, prep_b = kept[a], kept[b]
    guess = inverse(odometry[b]) @ odometry[a]
    best = _best_registration(policy, prep_a, prep_b, guess)
    if best is None or best.fitness < loops.min_fitness:
        # Drift put the guess too far for image alignment: let the geometry pull it in first,
        # and believe it where image alignment from there agrees (two methods, one answer).
        start, fitness = coarse_icp(
            prep_a, prep_b, guess, cloud_of=clouds, relative_change=loops.icp_relative_change
        )
        if fitness < loops.icp_min_fitness:
            return FAR
        best = _confirmed(policy, prep_a, prep_b, start)
    return None if best is None else _loop_edge(policy, a, b, prep_a, prep_b, guess, best, loops)


def _far_loop(policy: OdometryPolicy, a: int, b: int, kept, odometry, loops: LoopSettings,
              budget: list[int]):  # fmt: skip
    """The loop edge b -> a by global registration (FPFH features, RANSAC, no guess) while
    ``budget`` lasts (costly: a few per run), else None."""
    if budget[0] <= 0:
        return None
    budget[0] -= 1
    prep_a, prep_b = kept[a], kept[b]
    start, fitness = _global_start(prep_a, prep_b)
    best = None if fitness < loops.icp_min_fitness else _confirmed(policy, prep_a, prep_b, start)
    if best is None:
        return None
    guess = inverse(odometry[b]) @ odometry[a]
    return _loop_edge(policy, a, b, prep_a, prep_b, guess, best, loops)


def _confirmed(policy: OdometryPolicy, prep_a, prep_b, start):
    """Image alignment from a geometric ``start`` (its fitness already passed), where the
    two agree."""
    best = _best_registration(policy, prep_a, prep_b, start)
    if best is None or not _agree(best.T_target_source, start):
        return None
    return best


def _loop_edge(policy: OdometryPolicy, a: int, b: int, prep_a, prep_b, guess, best,
               loops: LoopSettings):  # fmt: skip
    """The edge of a confirmed registration ``best``, None where it corrects odometry's
    ``guess`` too far or does not constrain every direction."""
    correction = inverse(guess) @ best.T_target_source
    if np.linalg.norm(correction[:3, 3]) > loops.max_correction_m:
        return None
    return _weighted_edge(policy, a, b, prep_a, prep_b, best.T_target_source, loops, kind="loop")


def _weighted_edge(policy: OdometryPolicy, a: int, b: int, prep_a, prep_b, T_b_a,
                   loops: LoopSettings, kind: str, robust: bool | None = None):  # fmt: skip
    """The edge b -> a of the registration ``T_b_a``, weighted by its information matrix
    (points of ``loops.point_sigma_m``); None where it does not constrain every direction."""
    info = policy.rgbd.information(prep_a, prep_b, T_b_a) / loops.point_sigma_m**2
    if np.linalg.matrix_rank(info) < 6:
        return None
    return posegraph.PoseEdge(i=b, j=a, T_i_j=T_b_a, information=info, kind=kind, robust=robust)


def _global_start(source: PreparedFrame, target: PreparedFrame, voxel_m: float = 0.05):
    """``T_target_source`` and its fitness from global registration of two keyframes' clouds."""
    result = align_maps(prepared_cloud(source, voxel_m / 2), prepared_cloud(target, voxel_m / 2),
                        voxel_m=voxel_m, ransac_iterations=20_000)  # fmt: skip
    return result.T_target_source, result.fitness


def _agree(T_a: np.ndarray, T_b: np.ndarray, max_m: float = 0.03, max_deg: float = 2.0) -> bool:
    metres, degrees = motion_size(inverse(T_a) @ T_b)
    return metres <= max_m and degrees <= max_deg


def _best_registration(policy: OdometryPolicy, source, target, init):
    best = None
    for method in (None, "intensity"):
        step = policy.rgbd.register(source, target, init, method)
        if step is not None and (best is None or step.fitness > best.fitness):
            best = step
    return best


def _follow_keyframes(odometry, keyframes, optimised: dict[int, np.ndarray]) -> list[np.ndarray]:
    """Every frame placed relative to the keyframe before it, as odometry had it."""
    poses = []
    current = keyframes[0]
    kf = set(keyframes)
    for i, T in enumerate(odometry):
        if i in kf:
            current = i
        poses.append(optimised[current] @ inverse(odometry[current]) @ T)
    return poses


# Nominal motion of AVD's moves (``T_prev_next`` in OpenCV camera axes, y down): a turn of
# 30 degrees about the camera's vertical axis, or a step of ~0.45 m.
GRID_TURN_DEG = 30.0
GRID_STEP_M = 0.45


def nominal_move(move: str) -> np.ndarray:
    """``T_from_to`` a move nominally makes (a grid scan's initial guess)."""
    turn = np.radians(GRID_TURN_DEG)
    if move in ("rotate_ccw", "rotate_cw"):
        angle = -turn if move == "rotate_ccw" else turn  # ccw from above = left = about -y
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])
    step = {"forward": (0, 0, 1), "backward": (0, 0, -1), "left": (-1, 0, 0), "right": (1, 0, 0)}
    if move not in step:
        raise ValueError(f"no nominal motion for move {move!r}")
    T = np.eye(4)
    T[:3, 3] = np.array(step[move], dtype=np.float64) * GRID_STEP_M
    return T


def is_grid_scan(seq: Sequence) -> bool:
    """Whether the view graph is AVD's move pointers (turns at positions), not frame order."""
    return any(n.move.startswith("rotate") for links in seq.adjacency.values() for n in links)


def estimate_grid_poses(
    seq: Sequence,
    policy: OdometryPolicy,
    graph: GraphSettings = GraphSettings(),
    progress: Callable[[int, int], None] | None = None,
    workers: int = 1,
    loops: LoopSettings = LoopSettings(),
) -> PoseEstimate:
    """Poses of a grid scan from its move pointers: every move registered from its nominal
    motion (``workers`` at once), a spanning tree for initial values, all moves as edges of one
    pose graph; with ``loops.grid_per_frame``, loops between frames the moves do not join."""
    clock = time.perf_counter()
    prepared = []
    for i, frame in enumerate(seq):
        prepared.append(policy.rgbd.prepare(frame))
        if progress:
            progress(i + 1, len(seq))
    moves: dict[tuple[int, int], tuple[int, int, str]] = {}
    for a, links in seq.adjacency.items():
        for link in links:
            moves.setdefault((min(a, link.index), max(a, link.index)), (a, link.index, link.move))
    # A frame takes part in several steps: its ICP cloud is made once (PreparedFrame hashes by
    # identity; two threads asking at once may both make it, the same points).
    clouds = functools.cache(prepared_cloud)

    def edge(move: tuple[int, int, str]) -> posegraph.PoseEdge:
        a, b, name = move
        return _move_edge(policy, prepared, a, b, nominal_move(name), graph, clouds)

    measured = dict(zip(moves, in_order(edge, moves.values(), workers)))
    sources = Counter("registered" if e.kind == "odometry" else "nominal"
                      for e in measured.values())  # fmt: skip
    seconds = {"odometry": time.perf_counter() - clock}
    clock = time.perf_counter()
    registered = [e for e in measured.values() if e.kind == "odometry"]
    root = _largest_component_root(len(seq), registered)
    initial, used = _spanning_tree_poses(root, list(measured.values()))
    nodes = sorted(initial)
    # Nominal moves are off by the real step and turn: they only join what registration left
    # apart, never pull on frames registration already ties together.
    edges = [e for e in registered if e.i in initial and e.j in initial] + used
    result = _optimised(initial, edges, nodes[0], graph)
    # A robust kernel only tempers a wrong registration: drop the ones the solution disowns,
    # bridge what that disconnects with nominal moves, and solve again from the first answer.
    bad = {key for key, r in result.edge_residuals.items() if r > 5.0}
    if bad:
        kept = [
            e
            for e in registered
            if (e.i, e.j) not in bad and (e.j, e.i) not in bad and e.i in initial and e.j in initial
        ]
        nominal = [e for e in measured.values() if e.kind != "odometry"]
        # A frame whose only move was disowned has no nominal stand-in: it is lost.
        reached, used = _spanning_tree_poses(root, kept + nominal)
        start = {k: result.poses[k] for k in reached}
        edges = [e for e in kept if e.i in reached and e.j in reached] + used
        fixed = nodes[0] if nodes[0] in reached else min(reached)
        result = _optimised(start, edges, fixed, graph)
        sources["dropped"] = len(registered) - len(kept)
    seconds["graph"] = time.perf_counter() - clock
    accepted, rejected = [], 0
    if loops.grid_per_frame:
        clock = time.perf_counter()
        found = _grid_loops(policy, prepared, result, edges, set(moves), nodes[0], graph, loops,
                            clouds, workers)  # fmt: skip
        result, accepted, rejected = found
        seconds["loops"] = time.perf_counter() - clock
    off = _off_their_place(result.poses, _places(seq), graph.place_tolerance_m)
    if off:
        # Such a frame hangs on a registration nothing else contradicted and that its place
        # refutes: its pose is unknown, and its edges must not pull on the rest.
        nominal = [e for e in measured.values() if e.kind != "odometry"]
        result = _solved_without(off, result, edges + accepted, nominal, graph)
        sources["off_place"] = len(off)
    poses = [result.poses.get(i) for i in range(len(seq))]
    return PoseEstimate(
        poses=poses,
        mode="estimate",
        keyframes=[k for k in nodes if k in result.poses],
        loops_accepted=len(accepted),
        loops_rejected=rejected,
        lost_frames=[i for i in range(len(seq)) if i not in result.poses],
        odometry_sources=dict(sources),
        graph_log=result.log_line(),
        seconds=seconds,
    )


def _places(seq: Sequence) -> list[list[int]]:
    """A grid scan's places: the frames its turns join (every heading at one position)."""
    n = len(seq)
    pairs = [(a, link.index) for a, links in seq.adjacency.items() for link in links
             if link.move.startswith("rotate")]  # fmt: skip
    rows, cols = (np.array(x, dtype=np.int64) for x in zip(*pairs)) if pairs else ([], [])
    joined = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(joined, directed=False)
    return [list(map(int, np.flatnonzero(label == k))) for k in np.unique(label)]


def _off_their_place(poses: dict[int, np.ndarray], places: list[list[int]],
                     tolerance_m: float | None) -> set[int]:  # fmt: skip
    """Frames farther from their place's median position than ``tolerance_m``, or three times
    the place's median spread where that is larger (a camera off the turning axis spreads a
    place's headings on a circle); none where ``tolerance_m`` is None. A place needs three
    posed frames for its median to outvote one."""
    if tolerance_m is None:
        return set()
    off = set()
    for place in places:
        posed = [k for k in place if k in poses]
        if len(posed) < 3:
            continue
        centres = np.array([poses[k][:3, 3] for k in posed])
        spread = np.linalg.norm(centres - np.median(centres, axis=0), axis=1)
        limit = max(tolerance_m, 3.0 * float(np.median(spread)))
        off |= {k for k, d in zip(posed, spread) if d > limit}
    return off


def _solved_without(off: set[int], result, edges, nominal, graph: GraphSettings):
    """The graph solved again from ``result`` without the frames ``off`` and their edges;
    nominal moves bridge what that leaves apart, frames still unreached are left out (lost, not
    counted as off their place). No residual or place check follows: one pass."""
    kept = [e for e in edges if e.i not in off and e.j not in off]
    bridges = [e for e in nominal if e.i not in off and e.j not in off]
    root = min(k for k in result.poses if k not in off)
    # Nominal moves only reach what the kept edges (loops too) leave apart.
    tied, _ = _spanning_tree_poses(root, kept)
    reached, used = _spanning_tree_poses(root, kept + bridges)
    present = {id(e) for e in kept}
    kept = [e for e in kept if e.i in reached and e.j in reached]
    kept += [e for e in used if id(e) not in present and not (e.i in tied and e.j in tied)]
    start = {k: result.poses[k] for k in reached}
    return _optimised(start, kept, root, graph)


def _grid_loops(policy, prepared, result, edges, moves: set[tuple[int, int]], fixed: int,
                graph: GraphSettings, loops: LoopSettings, clouds, workers: int):  # fmt: skip
    """(the solution, loop edges kept, loop checks refused) once frames the moves do not join
    but the first solution places near one another in place and view are registered from it.

    A grid scan's moves only tie neighbouring positions, so its poses drift along the grid as
    a tour's drift along its path; positions two or more moves apart that face one way see the
    same things, and registering them closes the grid's loops."""
    candidates = _grid_loop_candidates(result.poses, moves, loops)

    def near(pair: tuple[int, int]):
        found = _near_loop(policy, pair[0], pair[1], prepared, result.poses, loops, clouds)
        return None if found is FAR else found

    found = in_order(near, candidates, workers)
    accepted = [e for e in found if e is not None]
    rejected = len(found) - len(accepted)
    if not accepted:
        return result, [], rejected
    start = dict(result.poses)
    solved = _optimised(start, edges + accepted, fixed, graph)
    outliers = {id(e) for e in accepted if solved.edge_residuals[(e.i, e.j)] > 5.0}
    if outliers:
        accepted = [e for e in accepted if id(e) not in outliers]
        solved = _optimised(start, edges + accepted, fixed, graph)
    return solved, accepted, rejected + len(outliers)


def _grid_loop_candidates(poses: dict[int, np.ndarray], moves: set[tuple[int, int]],
                          loops: LoopSettings) -> list[tuple[int, int]]:  # fmt: skip
    """Pairs (a, b), a > b (frame indices, not time: a grid scan has no order), of posed
    frames within ``loops.radius_m`` and ``loops.angle_deg`` of one another that no move
    joins: each frame's ``loops.grid_per_frame`` nearest."""
    frames = np.array(sorted(poses))
    centres = np.array([poses[k][:3, 3] for k in frames])
    views = np.array([poses[k][:3, 2] for k in frames])
    out = []
    for n, a in enumerate(frames):
        dist = np.linalg.norm(centres[:n] - centres[n], axis=1)
        angle = np.degrees(np.arccos(np.clip(views[:n] @ views[n], -1, 1)))
        ok = np.flatnonzero((dist < loops.radius_m) & (angle < loops.angle_deg))
        ok = [int(frames[m]) for m in ok[np.argsort(dist[ok], kind="stable")]
              if (int(frames[m]), int(a)) not in moves]  # fmt: skip
        out += [(int(a), b) for b in ok[: loops.grid_per_frame]]
    return out


def _optimised(initial, edges, fixed: int | None, graph: GraphSettings, priors=None):
    kernel, width = graph.robust_kernel, graph.kernel_width
    return posegraph.optimize(
        initial, edges, fixed=fixed, priors=priors, robust_kernel=kernel, kernel_width=width
    )


def _move_edge(policy: OdometryPolicy, prepared, a: int, b: int, nominal, graph: GraphSettings,
               clouds: Callable | None = None):  # fmt: skip
    """The edge a -> b: registered from the nominal move, or the nominal move, loosely.

    A step's true length and direction are only roughly the nominal one (the nearest position
    within 30 degrees of the heading, 0.3-1 m away): geometry (ICP) pulls it in first and image
    alignment must then agree with it; a turn is registered from the nominal turn directly.
    """
    is_turn = bool(np.allclose(nominal[:3, 3], 0.0))
    start, icp_fitness = (
        (nominal, 1.0)
        if is_turn
        else coarse_icp(prepared[b], prepared[a], nominal, cloud_of=clouds)  # fmt: skip
    )
    best = _best_registration(policy, prepared[b], prepared[a], start)
    ok = (
        best is not None
        and best.fitness >= policy.min_fitness  # 30-degree turns overlap by half at most
        and _agree(best.T_target_source, nominal, max_m=0.35 if is_turn else 0.8, max_deg=15.0)
        and (is_turn or (icp_fitness >= 0.5 and _agree(best.T_target_source, start)))
    )
    if ok:
        return posegraph.PoseEdge(
            i=a, j=b, T_i_j=best.T_target_source, sigmas=graph.odometry_sigmas, kind="odometry",
            robust=True,
        )  # fmt: skip
    loose = (0.1, 0.1, 0.1, 0.25, 0.25, 0.25)
    return posegraph.PoseEdge(i=a, j=b, T_i_j=nominal, sigmas=loose, kind="loop", robust=True)


def _largest_component_root(n: int, edges: list[posegraph.PoseEdge]) -> int:
    """The first frame of the largest group of frames that registered edges tie together."""
    roots = posegraph.component_roots(range(n), edges)
    sizes = Counter(roots.values())
    first: dict[int, int] = {}
    for i in range(n):
        first.setdefault(roots[i], i)
    return first[max(sizes, key=lambda r: (sizes[r], -first[r]))]


def _spanning_tree_poses(root: int, edges: list[posegraph.PoseEdge]):
    """Initial ``T_world_cam`` from ``root`` through registered edges, nominal moves only where
    registration leaves frames unreached; and the nominal edges that were needed."""
    links: dict[int, list[tuple[int, np.ndarray, posegraph.PoseEdge]]] = {}
    for e in edges:
        links.setdefault(e.i, []).append((e.j, e.T_i_j, e))
        links.setdefault(e.j, []).append((e.i, inverse(e.T_i_j), e))
    poses = {root: np.eye(4)}
    used = []

    def grow(frontier: list[int]) -> None:
        while frontier:
            a = frontier.pop()
            for b, T, e in links.get(a, []):
                if b not in poses and e.kind == "odometry":
                    poses[b] = orthonormalized(poses[a] @ T)
                    frontier.append(b)

    grow([root])
    while True:
        bridge = next(
            ((a, b, T, e) for a in list(poses) for b, T, e in links.get(a, []) if b not in poses),
            None,
        )
        if bridge is None:
            return poses, used
        a, b, T, e = bridge
        poses[b] = orthonormalized(poses[a] @ T)
        used.append(e)
        grow([b])


def _in_given_frame(seq: Sequence, estimate: PoseEstimate) -> PoseEstimate:
    """A grid-scan estimate moved into the frame of the given poses (refine mode).

    The moves' registrations are the measurements; the given poses, noisy, only say where the
    scan lies: the rigid transform that best fits the estimate onto them (Umeyama on the
    camera centres of the frames that have both).
    """
    pairs = [
        (e, seq.pose(i))
        for i, e in enumerate(estimate.poses)
        if e is not None and seq.pose(i) is not None
    ]
    if len(pairs) < 3:
        return estimate
    P = np.array([e[:3, 3] for e, _ in pairs]).T
    Q = np.array([g[:3, 3] for _, g in pairs]).T
    R, t, _ = umeyama_alignment(P, Q, with_scale=False)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    estimate.poses = [None if p is None else orthonormalized(T @ p) for p in estimate.poses]
    estimate.mode = "refine"
    return estimate
