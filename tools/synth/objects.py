"""Household object instances: one shape per category, a printed label per instance, placement.

Instances of a category share their shape and differ only in their labels; a few pairs are
deliberately alike (the same design in another colour), as real product lines are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.geometry import make_T
from tools.synth import textures
from tools.synth.house import Support
from tools.synth.scene import BOX_LABEL, BOX_TILED, CYLINDER_LABEL, Atlas, Part, placed

CATEGORIES = ("can", "bottle", "box", "soap", "other")

# Per category: parts as (shape, size (x, y, z) m, centre z above the base, which texture) and
# the radius of the footprint used to keep objects apart. "label" is the instance's label.
SHAPES = {
    "can": ([("cylinder", (0.066, 0.066, 0.122), 0.061, "label")], 0.033),
    "bottle": (
        [
            ("cylinder", (0.07, 0.07, 0.16), 0.08, "label"),
            ("cone", (0.07, 0.07, 0.05), 0.185, "glass"),
            ("cylinder", (0.026, 0.026, 0.04), 0.23, "glass"),
            ("cylinder", (0.03, 0.03, 0.02), 0.26, "cap"),
        ],
        0.035,
    ),
    "box": ([("box", (0.19, 0.07, 0.28), 0.14, "label")], 0.1),
    "soap": (
        [
            ("box", (0.08, 0.05, 0.15), 0.075, "label"),
            ("cylinder", (0.02, 0.02, 0.03), 0.165, "cap"),
            ("box", (0.045, 0.016, 0.016), 0.185, "cap"),
        ],
        0.047,
    ),
    "other": (
        [
            ("cylinder", (0.09, 0.09, 0.11), 0.055, "label"),
            ("cylinder", (0.096, 0.096, 0.02), 0.12, "cap"),
        ],
        0.048,
    ),
}


@dataclass(frozen=True)
class ObjectInstance:
    """A household object: id (1-based), name, category and its texture indices in the atlas."""

    instance_id: int
    name: str
    category: str
    label_texture: int
    glass_texture: int
    cap_texture: int
    alike_of: int | None = None  # the instance whose design this one copies, if any

    @property
    def height_m(self) -> float:
        parts, _ = SHAPES[self.category]
        return max(z + size[2] / 2 for _, size, z, _ in parts)

    @property
    def radius_m(self) -> float:
        return SHAPES[self.category][1]


@dataclass(frozen=True)
class Placement:
    """Where an instance stands in one scan: base centre on a support, turned by ``yaw_rad``."""

    instance_id: int
    x: float
    y: float
    z: float
    yaw_rad: float


def make_instances(rng: np.random.Generator, atlas: Atlas, count: int, alike_pairs: int = 3):
    """``count`` instances spread over the five categories, ``alike_pairs`` of them near-copies."""
    weights = np.array([8, 7, 7, 5, 5], dtype=float)
    per_category = np.floor(weights / weights.sum() * count).astype(int)
    per_category[: count - per_category.sum()] += 1
    instances, labels = [], {}
    for category, n in zip(CATEGORIES, per_category):
        for k in range(n):
            iid = len(instances) + 1
            alike = None
            if k % 2 == 1 and sum(i.alike_of is not None for i in instances) < alike_pairs:
                alike = iid - 1
                label = textures.similar_label(rng, labels[alike])
            else:
                label = textures.label_texture(rng)
            labels[iid] = label
            glass = textures.solid_texture(tuple(rng.uniform(40, 200, 3)), rng)
            cap = textures.solid_texture(tuple(rng.uniform(20, 240, 3)), rng)
            instances.append(
                ObjectInstance(
                    instance_id=iid,
                    name=f"{category}_{k + 1:02d}",
                    category=category,
                    label_texture=atlas.add(label),
                    glass_texture=atlas.add(glass),
                    cap_texture=atlas.add(cap),
                    alike_of=alike,
                )
            )
    return instances


def object_parts(instance: ObjectInstance, placement: Placement) -> list[Part]:
    """The instance's parts in the world, standing where ``placement`` puts it."""
    T_world_base = placed(placement.x, placement.y, placement.z, placement.yaw_rad)
    texture = {
        "label": instance.label_texture,
        "glass": instance.glass_texture,
        "cap": instance.cap_texture,
    }
    parts = []
    for shape, size, z, which in SHAPES[instance.category][0]:
        if which != "label":
            mapping = BOX_TILED
        else:
            mapping = BOX_LABEL if shape == "box" else CYLINDER_LABEL
        parts.append(
            Part(
                shape=shape,
                size_m=size,
                T_world_local=T_world_base @ make_T(np.eye(3), [0.0, 0.0, z]),
                texture=texture[which],
                mapping=mapping,
                uv_scale_m=0.05,
                instance_id=instance.instance_id,
            )
        )
    return parts


def place_objects(
    rng: np.random.Generator,
    instances: list[ObjectInstance],
    supports: list[Support],
    keep: dict[int, Placement] | None = None,
) -> dict[int, Placement]:
    """Placements of every instance on the supports, clustered so objects touch and occlude.

    Instances in ``keep`` stay where they are; the others are placed anew. Supports that
    already hold objects attract more, which makes clutter.
    """
    placements: dict[int, Placement] = dict(keep or {})
    on_support = {i: [] for i in range(len(supports))}
    for p in placements.values():
        on_support[_support_of(p, supports)].append(p)
    radius = {i.instance_id: i.radius_m for i in instances}
    for inst in instances:
        if inst.instance_id in placements:
            continue
        fits = [
            k
            for k, s in enumerate(supports)
            if s.clearance_m > inst.height_m + 0.02
            and min(s.x1 - s.x0, s.y1 - s.y0) > 2 * inst.radius_m
        ]
        for _ in range(200):
            weights = np.array([supports[k].area * (1 + 3 * len(on_support[k])) for k in fits])
            k = fits[rng.choice(len(fits), p=weights / weights.sum())]
            s, r = supports[k], inst.radius_m
            x, y = rng.uniform(s.x0 + r, s.x1 - r), rng.uniform(s.y0 + r, s.y1 - r)
            if on_support[k] and rng.random() < 0.4:  # set it right beside another: they touch
                o = on_support[k][rng.integers(len(on_support[k]))]
                a = rng.uniform(0, 2 * np.pi)
                x = o.x + (r + radius[o.instance_id]) * np.cos(a)
                y = o.y + (r + radius[o.instance_id]) * np.sin(a)
                if not (s.x0 + r <= x <= s.x1 - r and s.y0 + r <= y <= s.y1 - r):
                    continue
            gap = rng.choice([0.0, 0.02, 0.05])
            clear = all(
                np.hypot(x - o.x, y - o.y) >= r + radius[o.instance_id] + gap - 1e-9
                or np.isclose(np.hypot(x - o.x, y - o.y), r + radius[o.instance_id])
                for o in on_support[k]
            )
            if clear:
                p = Placement(
                    inst.instance_id, float(x), float(y), s.z, float(rng.uniform(-np.pi, np.pi))
                )
                placements[inst.instance_id] = p
                on_support[k].append(p)
                break
        else:
            raise RuntimeError(f"no room for {inst.name} on the furniture: use fewer instances")
    return placements


def _support_of(p: Placement, supports: list[Support]) -> int:
    for k, s in enumerate(supports):
        if s.x0 <= p.x <= s.x1 and s.y0 <= p.y <= s.y1 and abs(s.z - p.z) < 1e-6:
            return k
    raise ValueError(f"placement of instance {p.instance_id} is on no support")
