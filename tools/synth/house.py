"""A house: 2-4 rooms with walls, doors, floors, a ceiling and furniture that objects stand on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tools.synth import textures
from tools.synth.scene import Atlas, Part, box_part

WALL_T = 0.1  # wall thickness, m
WALL_H = 2.5  # wall height, m
DOOR_W = 1.0  # door opening, m
DOOR_H = 2.1


@dataclass(frozen=True)
class Room:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)


@dataclass(frozen=True)
class Support:
    """A horizontal surface objects can stand on: an axis-aligned rectangle at height ``z``."""

    x0: float
    y0: float
    x1: float
    y1: float
    z: float
    clearance_m: float  # free height above it (shelf boards have one above)

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass
class House:
    rooms: list[Room]
    doors: list[tuple[float, float]]  # door centres (x, y)
    parts: list[Part] = field(default_factory=list)
    supports: list[Support] = field(default_factory=list)
    footprints: list[tuple[float, float, float, float]] = field(default_factory=list)
    # Spots ~0.4 m in front of furniture that holds objects, per room: where a robot looks closely.
    viewpoints: dict[int, list[tuple[float, float]]] = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (
            min(r.x0 for r in self.rooms),
            min(r.y0 for r in self.rooms),
            max(r.x1 for r in self.rooms),
            max(r.y1 for r in self.rooms),
        )


def _room_grid(rng: np.random.Generator, n_rooms: int) -> list[Room]:
    cols, rows = {1: (1, 1), 2: (2, 1), 3: (3, 1), 4: (2, 2)}[n_rooms]
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(3.6, 5.0, cols))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(3.6, 5.0, rows))])
    return [Room(xs[i], ys[j], xs[i + 1], ys[j + 1]) for j in range(rows) for i in range(cols)]


def _wall_with_door(
    axis: str, fixed: float, a: float, b: float, door_at: float | None, texture: int
) -> list[Part]:
    """Wall segments along ``axis`` from a to b at the fixed coordinate, with an optional door."""
    spans = [(a, b)] if door_at is None else [(a, door_at - DOOR_W / 2), (door_at + DOOR_W / 2, b)]
    parts = []
    for s0, s1 in spans:
        parts.append(_wall_piece(axis, fixed, s0, s1, 0.0, WALL_H, texture))
    if door_at is not None:  # the lintel above the opening
        d0, d1 = door_at - DOOR_W / 2, door_at + DOOR_W / 2
        parts.append(_wall_piece(axis, fixed, d0, d1, DOOR_H, WALL_H, texture))
    return parts


def _wall_piece(axis, fixed, s0, s1, z0, z1, texture) -> Part:
    length, mid, zc, h = s1 - s0, (s0 + s1) / 2, (z0 + z1) / 2, z1 - z0
    if axis == "x":
        return box_part((mid, fixed, zc), (length, WALL_T, h), texture, uv_scale_m=1.6)
    return box_part((fixed, mid, zc), (WALL_T, length, h), texture, uv_scale_m=1.6)


def _shell(rng: np.random.Generator, rooms: list[Room], atlas: Atlas) -> tuple[list, list]:
    parts, doors = [], []
    x0, y0 = min(r.x0 for r in rooms), min(r.y0 for r in rooms)
    x1, y1 = max(r.x1 for r in rooms), max(r.y1 for r in rooms)
    outer = atlas.add(textures.surface_texture(rng, "wall"))
    parts += _wall_with_door("x", y0 - WALL_T / 2, x0 - WALL_T, x1 + WALL_T, None, outer)
    parts += _wall_with_door("x", y1 + WALL_T / 2, x0 - WALL_T, x1 + WALL_T, None, outer)
    parts += _wall_with_door("y", x0 - WALL_T / 2, y0, y1, None, outer)
    parts += _wall_with_door("y", x1 + WALL_T / 2, y0, y1, None, outer)
    for i, a in enumerate(rooms):
        for b in rooms[i + 1 :]:
            inner = atlas.add(textures.surface_texture(rng, "wall"))
            if np.isclose(a.x1, b.x0) and np.isclose(a.y0, b.y0):  # side by side in x
                door = rng.uniform(a.y0 + 0.9, a.y1 - 0.9)
                parts += _wall_with_door("y", a.x1, a.y0, a.y1, door, inner)
                doors.append((a.x1, door))
            elif np.isclose(a.y1, b.y0) and np.isclose(a.x0, b.x0):  # stacked in y
                door = rng.uniform(a.x0 + 0.9, a.x1 - 0.9)
                parts += _wall_with_door("x", a.y1, a.x0, a.x1, door, inner)
                doors.append((door, a.y1))
    for r in rooms:
        floor = atlas.add(textures.surface_texture(rng, "floor"))
        size = (r.x1 - r.x0, r.y1 - r.y0, 0.05)
        parts.append(box_part((*r.center, -0.025), size, floor, uv_scale_m=2.0))
    ceiling = atlas.add(textures.surface_texture(rng, "ceiling"))
    size = (x1 - x0 + 2 * WALL_T, y1 - y0 + 2 * WALL_T, 0.05)
    parts.append(
        box_part(((x0 + x1) / 2, (y0 + y1) / 2, WALL_H + 0.025), size, ceiling, uv_scale_m=2.0)
    )
    return parts, doors


# Furniture: (name, footprint width along the wall, depth, builder). Builders return parts and
# supports in a local frame whose x runs along the wall and whose y points away from it.
def _table(w, d, wood, h=0.75):
    parts = [("box", (0, 0, h - 0.02), (w, d, 0.04), wood)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg = (sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.04) / 2)
            parts.append(("box", leg, (0.05, 0.05, h - 0.04), wood))
    return parts, [(-w / 2 + 0.04, -d / 2 + 0.04, w / 2 - 0.04, d / 2 - 0.04, h, 1.2)]


def _shelf(w, d, wood, levels=(0.05, 0.45, 0.85, 1.25, 1.65)):
    top = levels[-1] + 0.02
    parts = [
        ("box", (-w / 2 + 0.01, 0, top / 2), (0.02, d, top), wood),
        ("box", (w / 2 - 0.01, 0, top / 2), (0.02, d, top), wood),
        ("box", (0, -d / 2 + 0.01, top / 2), (w, 0.02, top), wood),
    ]
    supports = []
    for i, z in enumerate(levels):
        parts.append(("box", (0, 0, z), (w - 0.04, d - 0.02, 0.02), wood))
        clearance = (levels[i + 1] - z - 0.03) if i + 1 < len(levels) else 0.6
        supports.append(
            (-w / 2 + 0.04, -d / 2 + 0.04, w / 2 - 0.04, d / 2 - 0.03, z + 0.01, clearance)
        )
    return parts, supports


def _counter(w, d, wood, h=0.9):
    return (
        [
            ("box", (0, 0, h / 2 - 0.02), (w, d, h - 0.04), wood),
            ("box", (0, 0, h - 0.02), (w + 0.02, d + 0.02, 0.04), wood),
        ],
        [(-w / 2 + 0.03, -d / 2 + 0.03, w / 2 - 0.03, d / 2 - 0.03, h, 1.0)],
    )


def _sofa(w, d, fabric):
    return (
        [
            ("box", (0, 0.05, 0.21), (w, d - 0.1, 0.42), fabric),
            ("box", (0, -d / 2 + 0.1, 0.45), (w, 0.2, 0.9), fabric),
            ("box", (-w / 2 + 0.1, 0.05, 0.32), (0.2, d - 0.1, 0.64), fabric),
            ("box", (w / 2 - 0.1, 0.05, 0.32), (0.2, d - 0.1, 0.64), fabric),
        ],
        [],
    )


def _fridge(w, d, metal):
    return [("box", (0, 0, 0.9), (w, d, 1.8), metal)], []


FURNITURE = {
    "table": (lambda rng: (rng.uniform(1.0, 1.4), rng.uniform(0.6, 0.8)), _table, "wood"),
    "side_table": (lambda rng: (0.5, 0.45), lambda w, d, t: _table(w, d, t, h=0.55), "wood"),
    "shelf": (lambda rng: (rng.uniform(0.8, 1.1), 0.35), _shelf, "wood"),
    "counter": (lambda rng: (rng.uniform(1.4, 2.0), 0.6), _counter, "wood"),
    "sofa": (lambda rng: (rng.uniform(1.6, 2.0), 0.85), _sofa, "fabric"),
    "fridge": (lambda rng: (0.7, 0.7), _fridge, "metal"),
}


def _wall_slots(room: Room, doors, rng):
    """Candidate (x, y, yaw) positions along the room's walls, facing into the room."""
    slots = []
    for side in range(4):
        for s in rng.permutation(np.linspace(0.15, 0.85, 5)):
            if side == 0:
                slots.append((room.x0 + s * (room.x1 - room.x0), room.y0, 0.0))
            elif side == 1:
                slots.append((room.x1, room.y0 + s * (room.y1 - room.y0), np.pi / 2))
            elif side == 2:
                slots.append((room.x0 + s * (room.x1 - room.x0), room.y1, np.pi))
            else:
                slots.append((room.x0, room.y0 + s * (room.y1 - room.y0), -np.pi / 2))
    return [slots[i] for i in rng.permutation(len(slots))]


def _overlaps(fp, others, margin):
    return any(
        fp[0] < o[2] + margin
        and o[0] < fp[2] + margin
        and fp[1] < o[3] + margin
        and o[1] < fp[3] + margin
        for o in others
    )


def _furnish(
    rng: np.random.Generator, house: House, atlas: Atlas, room_index: int, kinds: list[str]
):
    room = house.rooms[room_index]
    door_fps = [(dx - 0.9, dy - 0.9, dx + 0.9, dy + 0.9) for dx, dy in house.doors]
    for kind in kinds:
        dims, build, material = FURNITURE[kind]
        w, d = dims(rng)
        texture = atlas.add(textures.surface_texture(rng, material))
        for wx, wy, yaw in _wall_slots(room, house.doors, rng):
            c, s = np.cos(yaw), np.sin(yaw)
            # The piece's centre sits half its depth in from the wall.
            cx, cy = wx - s * (d / 2 + 0.02), wy + c * (d / 2 + 0.02)
            half = (abs(c) * w + abs(s) * d) / 2, (abs(s) * w + abs(c) * d) / 2
            fp = (cx - half[0], cy - half[1], cx + half[0], cy + half[1])
            inside = fp[0] > room.x0 and fp[1] > room.y0 and fp[2] < room.x1 and fp[3] < room.y1
            if not inside or _overlaps(fp, house.footprints + door_fps, 0.15):
                continue
            built = build(w, d, texture)
            _add_piece(house, built, cx, cy, yaw)
            house.footprints.append(fp)
            if built[1]:
                reach = d / 2 + 0.4
                house.viewpoints.setdefault(room_index, []).append((cx - s * reach, cy + c * reach))
            break


def _add_piece(house: House, built, cx: float, cy: float, yaw: float) -> None:
    pieces, supports = built
    c, s = np.cos(yaw), np.sin(yaw)
    for _, (lx, ly, lz), size, texture in pieces:
        wx, wy = cx + c * lx - s * ly, cy + s * lx + c * ly
        house.parts.append(box_part((wx, wy, lz), size, texture, yaw=yaw, uv_scale_m=1.0))
    for x0, y0, x1, y1, z, clearance in supports:
        corners = np.array([[x0, y0], [x1, y1]])
        world = np.stack(
            [
                cx + c * corners[:, 0] - s * corners[:, 1],
                cy + s * corners[:, 0] + c * corners[:, 1],
            ],
            1,
        )
        lo, hi = world.min(0), world.max(0)
        house.supports.append(Support(lo[0], lo[1], hi[0], hi[1], z, clearance))


def build_house(
    rng: np.random.Generator, atlas: Atlas, rooms_min: int = 2, rooms_max: int = 4
) -> House:
    """A furnished house; every room gets at least two pieces that objects can stand on."""
    rooms = _room_grid(rng, int(rng.integers(rooms_min, rooms_max + 1)))
    parts, doors = _shell(rng, rooms, atlas)
    house = House(rooms=rooms, doors=doors, parts=parts)
    holders = ["table", "shelf", "counter", "side_table"]
    for index in range(len(rooms)):
        kinds = list(rng.choice(holders, size=2, replace=False))
        kinds += list(
            rng.choice(
                ["sofa", "fridge", "shelf", "side_table", "table"],
                size=rng.integers(1, 3),
                replace=False,
            )
        )
        _furnish(rng, house, atlas, index, kinds)
    return house
