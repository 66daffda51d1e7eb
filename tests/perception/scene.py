"""A tiny ray-cast scene for perception tests: a floor, a wall and three boxes, exact depth
and a per-pixel object id, seen from any pose."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from mapping.frame import BoxAnnotation, Frame, Intrinsics
from mapping.geometry import make_T
from perception.association import DepthView

INTRINSICS = Intrinsics(width=320, height=240, fx=260.0, fy=260.0, cx=159.5, cy=119.5)
# Boxes (id, min corner, size) in a world with z up; the camera looks along +x.
OBJECTS = (
    (1, (2.0, -0.6, 0.0), (0.25, 0.3, 0.45)),
    (2, (2.2, 0.05, 0.0), (0.2, 0.2, 0.3)),
    (3, (1.8, 0.55, 0.0), (0.3, 0.25, 0.35)),
)


def _scene() -> tuple[o3d.t.geometry.RaycastingScene, dict[int, int]]:
    scene = o3d.t.geometry.RaycastingScene()
    ids = {}
    floor = o3d.geometry.TriangleMesh.create_box(6.0, 6.0, 0.01).translate((-1.0, -3.0, -0.01))
    wall = o3d.geometry.TriangleMesh.create_box(0.05, 6.0, 3.0).translate((3.5, -3.0, 0.0))
    for mesh in (floor, wall):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    for instance, corner, size in OBJECTS:
        box = o3d.geometry.TriangleMesh.create_box(*size).translate(corner)
        ids[scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))] = instance
    return scene, ids


def pose(x: float, y: float, yaw_deg: float, height: float = 0.8, pitch_deg: float = -15.0):
    """T_world_cam of a camera at (x, y, height) looking along yaw (0 = +x), pitched down."""
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return make_T(np.stack([right, down, forward], axis=1), np.array([x, y, height]))


def render(T_world_cam: np.ndarray, index: int = 0) -> tuple[Frame, np.ndarray]:
    """A frame (depth exact, rgb by object id, boxes of the visible objects) and its HxW id map."""
    scene, ids = _scene()
    k = INTRINSICS
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
    directions = cam.reshape(-1, 3) @ T_world_cam[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_world_cam[:3, 3], directions.shape), directions], 1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    depth = hit["t_hit"].numpy().reshape(k.height, k.width)  # rays have unit z: t is depth
    geometry = hit["geometry_ids"].numpy().reshape(k.height, k.width).astype(np.int64)
    instance = np.vectorize(lambda g: ids.get(int(g), 0))(geometry)
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    palette = np.array([[120, 120, 120], [200, 40, 40], [40, 200, 40], [40, 40, 200]], np.uint8)
    boxes = tuple(
        BoxAnnotation(visible_box(instance, i), i, "box", 1) for i in np.unique(instance) if i
    )
    frame = Frame(
        index, float(index), f"{index:03d}", palette[instance], depth, k, T_world_cam, boxes
    )
    return frame, instance


def visible_box(instance: np.ndarray, i: int) -> tuple[float, float, float, float]:
    rows, cols = np.nonzero(instance == i)
    return float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)


FLAT = Intrinsics(width=200, height=200, fx=100.0, fy=100.0, cx=99.5, cy=99.5)


def flat_view(x_m: float = 0.0, depth_m: float = 2.0) -> DepthView:
    """A camera at x looking along +z at a flat surface ``depth_m`` ahead, full resolution."""
    T = make_T(np.eye(3), np.array([x_m, 0.0, 0.0]))
    return DepthView(np.full((200, 200), depth_m, np.float32), FLAT, 1.0, T)
