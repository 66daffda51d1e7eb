"""The renderable scene: textured box and cylinder parts, and the atlas their textures live in."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from mapping.geometry import make_T

# How a part's surface point turns into texture coordinates.
BOX_TILED = 0  # planar per face, the tile repeating every `uv_scale_m` metres (walls, furniture)
BOX_LABEL = 1  # planar per face, one label stretched over each face (boxes, soap)
CYLINDER_LABEL = 2  # wrapped around the local z axis, caps in the label's top row (cans, bottles)


@dataclass
class Atlas:
    """All textures of a scene in one array, so shading is one gather per frame."""

    textures: list[np.ndarray] = field(default_factory=list)

    def add(self, texture: np.ndarray) -> int:
        self.textures.append(texture)
        return len(self.textures) - 1

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """(T x H x Wmax x 3 uint8 atlas, T widths)."""
        h = self.textures[0].shape[0]
        w = max(t.shape[1] for t in self.textures)
        atlas = np.zeros((len(self.textures), h, w, 3), dtype=np.uint8)
        for i, t in enumerate(self.textures):
            atlas[i, :, : t.shape[1]] = t
        return atlas, np.array([t.shape[1] for t in self.textures])


@dataclass(frozen=True)
class Part:
    """One box or cylinder of the scene, in its own local frame placed by ``T_world_local``.

    A box spans ``±size_m/2`` about its local origin; a cylinder has radius ``size_m[0]/2`` and
    height ``size_m[2]`` along local z, centred on the origin. ``instance_id`` is 0 for the house
    and furniture, the object's id for parts of a household object.
    """

    shape: str  # "box" or "cylinder" or "cone"
    size_m: tuple[float, float, float]
    T_world_local: np.ndarray
    texture: int
    mapping: int = BOX_TILED
    uv_scale_m: float = 0.5
    instance_id: int = 0

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """The part's triangle mesh in world coordinates."""
        sx, sy, sz = self.size_m
        if self.shape == "box":
            mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
            mesh.translate((-sx / 2, -sy / 2, -sz / 2))
        elif self.shape == "cylinder":
            mesh = o3d.geometry.TriangleMesh.create_cylinder(sx / 2, sz, resolution=24, split=1)
        elif self.shape == "cone":
            mesh = o3d.geometry.TriangleMesh.create_cone(sx / 2, sz, resolution=24, split=1)
            mesh.translate((0, 0, -sz / 2))
        else:
            raise ValueError(f"unknown part shape {self.shape!r}")
        return mesh.transform(self.T_world_local)

    def corners_world(self) -> np.ndarray:
        """The 8 corners (8x3) of the part's local bounding box, in world coordinates."""
        half = np.array(self.size_m) / 2
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        local = signs * half
        return local @ self.T_world_local[:3, :3].T + self.T_world_local[:3, 3]


def placed(x: float, y: float, z: float, yaw_rad: float = 0.0) -> np.ndarray:
    """``T_world_local`` of something at ``(x, y, z)`` turned by ``yaw_rad`` about world z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [x, y, z])


def box_part(center, size, texture: int, yaw: float = 0.0, **kw) -> Part:
    """A box part of ``size`` (x, y, z metres) centred at ``center``."""
    return Part("box", tuple(float(s) for s in size), placed(*center, yaw), texture, **kw)
