"""Where the camera goes: a robot's continuous tour of the house and an AVD-like grid scan.

Both follow routes planned on a clearance map of the floor, so the camera never passes through
walls or furniture. The tour returns to where it started, so a later loop closure has loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra

from mapping.geometry import make_T
from tools.synth.house import WALL_T, House

CELL = 0.05  # clearance-map resolution, m
AVD_MOVES = ("forward", "backward", "left", "right", "rotate_cw", "rotate_ccw")


@dataclass(frozen=True)
class Capture:
    """Camera poses of one capture, their timestamps (s) and, for a grid scan, AVD's pointers."""

    kind: str  # "trajectory" or "grid"
    timestamps_s: np.ndarray
    T_world_cam: np.ndarray  # N x 4 x 4
    moves: tuple[dict[str, int], ...] | None = None


def camera_pose(x: float, y: float, z: float, yaw: float, pitch: float) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at (x, y, z) looking along yaw (from +x), pitch (up)."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return make_T(np.stack([right, down, forward], axis=1), [x, y, z])


class FloorMap:
    """Where a robot of ``radius_m`` can stand, and shortest clear paths between places."""

    def __init__(self, house: House, radius_m: float = 0.3):
        x0, y0, x1, y1 = house.bounds
        self.origin = np.array([x0, y0])
        shape = (int(np.ceil((x1 - x0) / CELL)), int(np.ceil((y1 - y0) / CELL)))
        xs = x0 + (np.arange(shape[0]) + 0.5) * CELL
        ys = y0 + (np.arange(shape[1]) + 0.5) * CELL
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        free = np.zeros(shape, dtype=bool)
        h = WALL_T / 2
        for r in house.rooms:
            free |= (gx > r.x0 + h) & (gx < r.x1 - h) & (gy > r.y0 + h) & (gy < r.y1 - h)
        for dx, dy in house.doors:
            free |= (np.abs(gx - dx) < 0.5) & (np.abs(gy - dy) < 0.5)
        for fx0, fy0, fx1, fy1 in house.footprints:
            free &= ~((gx > fx0) & (gx < fx1) & (gy > fy0) & (gy < fy1))
        self.clearance = ndimage.distance_transform_edt(free) * CELL
        self.ok = self.clearance >= radius_m
        self.centres = np.stack([gx, gy], axis=-1)

    def cell(self, xy) -> tuple[int, int]:
        i, j = np.floor((np.asarray(xy) - self.origin) / CELL).astype(int)
        return int(np.clip(i, 0, self.ok.shape[0] - 1)), int(np.clip(j, 0, self.ok.shape[1] - 1))

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Clearance (m) at each point of an Nx2 array."""
        ij = np.floor((xy - self.origin) / CELL).astype(int)
        ij = np.clip(ij, 0, np.array(self.ok.shape) - 1)
        return self.clearance[ij[:, 0], ij[:, 1]]

    def nearest_ok(self, xy, roomy: float = 0.5) -> np.ndarray:
        """The clear spot nearest to ``xy``, preferring roomy ones by ``roomy`` m per m."""
        d = np.linalg.norm(self.centres - np.asarray(xy), axis=-1) - roomy * self.clearance
        d[~self.ok] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        return self.centres[i, j]

    def path(self, a, b) -> np.ndarray:
        """A clear path (Mx2 points) from ``a`` to ``b`` that keeps away from obstacles."""
        idx = -np.ones(self.ok.shape, dtype=int)
        idx[self.ok] = np.arange(self.ok.sum())
        rows, cols, weights = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            src = idx[
                max(0, -di) : idx.shape[0] - max(0, di), max(0, -dj) : idx.shape[1] - max(0, dj)
            ]
            dst = idx[max(0, di) :, max(0, dj) : idx.shape[1] + min(0, dj) or None]
            dst = dst[: src.shape[0], : src.shape[1]]
            both = (src >= 0) & (dst >= 0)
            clear = self.clearance[self.ok][dst[both]]
            rows.append(src[both])
            cols.append(dst[both])
            weights.append(np.hypot(di, dj) * CELL * (1.0 + 0.3 / clear))
        n = int(self.ok.sum())
        graph = sparse.coo_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        ).tocsr()
        start, goal = idx[self.cell(a)], idx[self.cell(b)]
        _, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
        if pred[goal] < 0 and goal != start:
            raise RuntimeError("no clear path between two rooms: the house is blocked")
        order = [goal]
        while order[-1] != start:
            order.append(pred[order[-1]])
        flat = self.centres[self.ok]
        return flat[np.array(order[::-1])]


def tour(house: House, floor: FloorMap, rooms: list[int], views_per_room: int | None = None):
    """A smooth clear route through ``rooms`` in order (Mx2, ~2 cm apart) and its stops.

    In each room but the last it goes to the centre, then close past the furniture that holds
    objects, as a robot exploring a home would. Stops are ``(route index, "centre" | "view")``.
    """
    stops = []
    for k, r in enumerate(rooms):
        centre = np.array(house.rooms[r].center)
        stops.append((floor.nearest_ok(centre), "centre"))
        if k + 1 < len(rooms):
            views = house.viewpoints.get(r, [])
            views = sorted(views, key=lambda p: np.arctan2(p[1] - centre[1], p[0] - centre[0]))
            views = views[:views_per_room] if views_per_room is not None else views
            stops += [(floor.nearest_ok(p, roomy=0.0), "view") for p in views]
    stops[0] = (stops[0][0], "start")  # the one full look around
    legs = [floor.path(a, b) for (a, _), (b, _) in zip(stops[:-1], stops[1:])]
    raw = np.concatenate([legs[0]] + [leg[1:] for leg in legs[1:]])
    route = _resampled(_smoothed(raw, floor), 0.02)
    # Stops sit where their legs begin, measured along the route (it may cross itself).
    raw_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(raw, axis=0), axis=1))])
    starts = np.cumsum([0] + [len(leg) - 1 for leg in legs[:-1]])
    scale = (len(route) - 1) / max(raw_arc[-1], 1e-9)
    found = [
        (int(min(round(raw_arc[i] * scale), len(route) - 1)), kind)
        for i, (_, kind) in zip(starts, stops[:-1])
    ]
    return route, found


def _smoothed(route: np.ndarray, floor: FloorMap) -> np.ndarray:
    for window in (9, 5, 1):
        kernel = np.ones(window) / window
        padded = np.pad(route, ((window // 2, window // 2), (0, 0)), mode="edge")
        smooth = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)], 1)
        if (floor.clearance_at(smooth) >= 0.2).all():
            return smooth
    return route


def _resampled(route: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, route = s[keep], route[keep]
    samples = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(samples, s, route[:, k]) for k in range(2)], axis=1)


def room_order(house: House) -> list[int]:
    """Rooms in a walking order through the doors, starting and ending in room 0."""
    n = len(house.rooms)
    linked = {i: set() for i in range(n)}
    for dx, dy in house.doors:
        touching = [
            i
            for i, r in enumerate(house.rooms)
            if r.x0 - 0.2 <= dx <= r.x1 + 0.2 and r.y0 - 0.2 <= dy <= r.y1 + 0.2
        ]
        for a in touching:
            linked[a].update(set(touching) - {a})
    order, seen = [0], {0}

    def visit(i):
        for j in sorted(linked[i]):
            if j not in seen:
                seen.add(j)
                order.append(j)
                visit(j)

    visit(0)
    return order + [0]


def _headings(route: np.ndarray) -> np.ndarray:
    d = np.gradient(route, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    k = 15  # ~30 cm of route: the robot turns gradually, not at every grid step
    padded = np.pad(yaw, k, mode="edge")
    return np.convolve(padded, np.ones(2 * k + 1) / (2 * k + 1), mode="valid")


def trajectory(
    rng: np.random.Generator,
    house: House,
    floor: FloorMap,
    frames: int,
    rate_hz: float = 10.0,
    height_m: float = 1.0,
    pitch_deg: float = -15.0,
    max_speed: float = 0.6,
    turn_rate_deg: float = 60.0,
) -> Capture:
    """A continuous robot tour of ``frames`` frames at ``rate_hz``: drives, pans, turns in place.

    The tour visits as many rooms as the frame budget allows at ``max_speed`` and comes back to
    its start; at each room it stops and turns in place.
    """
    order = room_order(house)[:-1]
    duration = frames / rate_hz
    omega = np.deg2rad(turn_rate_deg)
    # As many rooms (and stops at furniture) as the frame budget allows, then back home.
    plans = [(k, v) for k in range(len(order), 0, -1) for v in (None, 2, 1, 0)]
    for n, (k, views) in enumerate(plans):
        route, stops = tour(house, floor, order[:k] + [0], views)
        if len(route) < 50:  # one room and no stops: circle in it instead
            route, stops = _room_loop(house, floor), [(0, "start")]
        yaw_path = _headings(route)
        signs = rng.choice([1.0, -1.0], size=len(stops))
        length = 0.02 * (len(route) - 1)
        speed = max_speed
        for _ in range(4):  # turning time depends a little on speed: settle it
            t, xy, yaw = _timeline(route, yaw_path, stops, signs, speed, omega)
            still = t[-1] - length / speed
            speed = length / max(duration - still, 1e-6)
            if speed > max_speed:
                break
        if speed <= max_speed or n == len(plans) - 1:
            speed = min(speed, max_speed)
            t, xy, yaw = _timeline(route, yaw_path, stops, signs, speed, omega)
            break
    times = np.arange(frames) / rate_hz
    x = np.interp(times, t, xy[:, 0])
    y = np.interp(times, t, xy[:, 1])
    psi = np.interp(times, t, yaw)
    phase = rng.uniform(0, 2 * np.pi, 2)
    z = height_m + 0.03 * np.sin(2 * np.pi * times / 9.0 + phase[0])
    pitch = np.deg2rad(pitch_deg + 4.0 * np.sin(2 * np.pi * times / 6.0 + phase[1]))
    poses = np.stack([camera_pose(*a) for a in zip(x, y, z, psi, pitch)])
    return Capture("trajectory", times, poses)


def _room_loop(house: House, floor: FloorMap) -> np.ndarray:
    """A clear circle of ~0.8 m radius in the first room (a house too cramped for a tour)."""
    cx, cy = house.rooms[0].center
    a = np.linspace(0, 2 * np.pi, 200)
    ring = np.stack([cx + 0.8 * np.cos(a), cy + 0.8 * np.sin(a)], 1)
    return _resampled(np.array([floor.nearest_ok(p) for p in ring]), 0.02)


def _turns(kind: str, sign: float) -> list[float]:
    """Turns in place (rad, in order) at a stop: a full look around where the tour starts, a
    look to either side in each room, a short sweep over furniture."""
    if kind == "start":
        return [sign * 2 * np.pi]
    half = np.deg2rad(90 if kind == "centre" else 25)
    return [sign * half, -2 * sign * half, sign * half]


def _timeline(route, yaw_path, stops, signs, speed, omega):
    """Dense (t, xy, yaw) samples: drive at ``speed`` with a pan, turn in place at the stops.

    The yaw never turns faster than ``omega`` (rad/s): where the route bends sharply, the robot
    stops and turns in place first, as a real base does.
    """
    ts, xys, yaws = [0.0], [route[0]], [yaw_path[0]]
    dt_step = 0.02 / max(speed, 1e-6)
    pan_amp, pan_period = np.deg2rad(30.0), 7.0
    at = {k: _turns(kind, sign) for (k, kind), sign in zip(stops, signs)}
    offset = 0.0  # accumulated turns in place (whole turns or sweeps that come back)

    def turn_in_place(angle: float, eased: bool = True) -> None:
        # A base speeds up and slows down (cosine profile, peak rate omega), never jerks.
        duration = abs(angle) / omega * (np.pi / 2 if eased else 1.0)
        n = max(2, int(duration / 0.05))
        start = yaws[-1]
        s = np.linspace(0.0, 1.0, n)[1:]
        profile = (1 - np.cos(np.pi * s)) / 2 if eased else s
        for a in angle * profile:
            ts.append(ts[-1] + duration / (n - 1))
            xys.append(xys[-1])
            yaws.append(start + a)

    for k in range(1, len(route)):
        for angle in at.pop(k - 1, []):
            turn_in_place(angle)
            offset += angle
        envelope = np.sin(np.pi * k / (len(route) - 1))
        pan = pan_amp * envelope * np.sin(2 * np.pi * (ts[-1] + dt_step) / pan_period)
        wanted = yaw_path[k] + offset + pan
        excess = abs(wanted - yaws[-1]) - omega * dt_step
        if excess > 0:
            turn_in_place(np.sign(wanted - yaws[-1]) * excess, eased=False)
        ts.append(ts[-1] + dt_step)
        xys.append(route[k])
        yaws.append(wanted)
    return np.array(ts), np.array(xys), np.array(yaws)


def grid_scan(
    rng: np.random.Generator,
    house: House,
    floor: FloorMap,
    frames: int,
    spacing_m: tuple[float, float] = (0.3, 0.6),
    headings: int = 12,
    height_m: float = 1.0,
    pitch_deg: float = -10.0,
) -> Capture:
    """An AVD-like scan: positions 0.3-0.6 m apart along a tour, ``headings`` views at each.

    Views at a position are ``360/headings`` degrees apart; the move pointers link turns at a
    position and steps to the nearest position in the direction of travel.
    """
    n_positions = int(np.ceil(frames / headings))
    route, stops = tour(house, floor, room_order(house))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    steps = np.cumsum(rng.uniform(*spacing_m, size=int(arc[-1] / spacing_m[0]) + 2))
    wanted = [arc[k] for k, kind in stops if kind == "view"]  # close to furniture first
    candidates = wanted + [s for s in np.concatenate([[0.0], steps]) if s <= arc[-1]]
    kept: list[float] = []
    for s in candidates:
        p = np.array([np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1])])
        if all(np.linalg.norm(p - q) >= spacing_m[0] for q in _points(kept, arc, route)):
            kept.append(s)
    kept = sorted(kept)[:n_positions] if len(kept) > n_positions else sorted(kept)
    positions = _points(kept, arc, route)
    positions = np.array(positions)
    step = 2 * np.pi / headings
    poses, times, moves = [], [], []
    base = rng.uniform(0, step)
    for i, p in enumerate(positions):
        for h in range(headings):
            jitter_xy = rng.normal(0, 0.005, 2)
            yaw = base + h * step + np.deg2rad(rng.normal(0, 1.0))
            poses.append(camera_pose(*(p + jitter_xy), height_m, yaw, np.deg2rad(pitch_deg)))
            times.append(float(len(times)))
            moves.append(_moves(i, h, positions, headings, base, spacing_m[1] * 1.7))
    return Capture("grid", np.array(times), np.stack(poses), tuple(moves))


def _points(arc_s: list[float], arc: np.ndarray, route: np.ndarray) -> list[np.ndarray]:
    return [
        np.array([np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1])]) for s in arc_s
    ]


def _moves(i, h, positions, headings, base, reach) -> dict[str, int]:
    step = 2 * np.pi / headings
    here = i * headings
    out = {"rotate_ccw": here + (h + 1) % headings, "rotate_cw": here + (h - 1) % headings}
    yaw = base + h * step
    for move, turn in (
        ("forward", 0.0),
        ("left", np.pi / 2),
        ("backward", np.pi),
        ("right", -np.pi / 2),
    ):
        direction = np.array([np.cos(yaw + turn), np.sin(yaw + turn)])
        d = positions - positions[i]
        dist = np.linalg.norm(d, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = (d @ direction) / dist
        ok = (dist > 1e-6) & (dist <= reach) & (cos > np.cos(np.pi / 6))
        if ok.any():
            j = int(np.flatnonzero(ok)[np.argmin(dist[ok])])
            out[move] = j * headings + h
    return out
