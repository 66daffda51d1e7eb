"""CPU rendering with Open3D's RaycastingScene: textured lit colour, exact depth, instance masks.

One ray per pixel through the camera model (distortion included), so what the renderer sees at
pixel (u, v) is exactly the world point that ``K`` and ``T_world_cam`` put there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from mapping.camera import CameraModel
from tools.synth.scene import BOX_LABEL, CYLINDER_LABEL, Atlas, Part

MISS = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass(frozen=True)
class RenderedView:
    """What the camera saw, before sensor noise.

    ``rgb`` float32 HxWx3 in 0..255; ``depth_m`` float32 HxW (z along the optical axis, 0 where a
    ray hit nothing); ``cos_incidence`` float32 HxW (|cos| of the angle between ray and surface);
    ``instance`` uint16 HxW (0 = no object); ``footprint_px`` maps each instance in view to the
    number of pixels it would cover with nothing in front of it.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    cos_incidence: np.ndarray
    instance: np.ndarray
    footprint_px: dict[int, int]


def _scene(meshes) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


class Renderer:
    """Renders views of a fixed set of parts; build one per scan (objects move between scans).

    Shading is Lambertian and the lights are fixed, so texture coordinates and light are worked
    out once per triangle corner here; a frame then costs one ray cast, a barycentric blend of
    those corner values and one texture gather per pixel.
    """

    def __init__(
        self,
        parts: list[Part],
        atlas: Atlas,
        lights_xyz: np.ndarray,
        nthreads: int = 0,
        seed: int = 0,
    ):
        self.nthreads = nthreads
        meshes = [p.mesh() for p in parts]
        self.scene = _scene(meshes)
        self.atlas, self.atlas_widths = atlas.stacked()
        self._atlas_rows = self.atlas.reshape(-1, 3)
        self.lights = np.asarray(lights_xyz, dtype=np.float64).reshape(-1, 3)
        counts = [len(m.triangles) for m in meshes]
        self.first_triangle = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
        corner = [self._corner_attributes(p, m) for p, m in zip(parts, meshes)]
        corner = np.concatenate(corner).astype(np.float32)  # triangles x 3 corners x (u, v, light)
        # Stored as a corner and two edges per attribute, each its own flat array (1-D gathers
        # are the cheapest): a hit's value is corner0 + b1 * edge1 + b2 * edge2.
        self.corner_terms = [
            [
                np.ascontiguousarray(term[:, c])
                for term in (corner[:, 0], corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
            ]
            for c in range(3)
        ]
        self.texture_of = np.concatenate(
            [np.full(n, p.texture) for p, n in zip(parts, counts)]
        ).astype(np.intp)
        self.instance_of = np.array([p.instance_id for p in parts], dtype=np.uint16)
        by_instance: dict[int, list[Part]] = {}
        for p in parts:
            if p.instance_id:
                by_instance.setdefault(p.instance_id, []).append(p)
        self.object_scenes = {i: _scene(q.mesh() for q in ps) for i, ps in by_instance.items()}
        self.object_corners = {
            i: np.concatenate([q.corners_world() for q in ps]) for i, ps in by_instance.items()
        }
        self._rays_cache: dict[CameraModel, np.ndarray] = {}
        self._inverse_norms: dict[CameraModel, np.ndarray] = {}

    def _corner_attributes(self, part: Part, mesh) -> np.ndarray:
        """Per triangle corner: texture (u, v) and light; triangles x 3 x 3."""
        world = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]  # T x 3 x 3
        T_local_world = np.linalg.inv(part.T_world_local)
        local = world @ T_local_world[:3, :3].T + T_local_world[:3, 3]
        n_local = np.cross(local[:, 1] - local[:, 0], local[:, 2] - local[:, 0])
        n_local /= np.linalg.norm(n_local, axis=1, keepdims=True) + 1e-12
        axis = np.argmax(np.abs(n_local), axis=1)[:, None].repeat(3, 1)
        # The two in-face coordinates: (horizontal, z) on side faces, (x, y) on top and bottom.
        c1 = np.where(axis == 0, local[..., 1], local[..., 0])
        c2 = np.where(axis == 2, local[..., 1], local[..., 2])
        size = np.array(part.size_m)
        u, v = c1 / part.uv_scale_m, -c2 / part.uv_scale_m
        if part.mapping == BOX_LABEL:
            s1 = np.where(axis == 0, size[1], size[0])
            s2 = np.where(axis == 2, size[1], size[2])
            sign = np.take_along_axis(n_local, axis[:, :1], 1) > 0
            face = axis * 2 + sign
            u = (face % 4 + c1 / s1 + 0.5) / 4.0
            v = 0.5 - c2 / s2
        elif part.mapping == CYLINDER_LABEL:
            side = np.abs(n_local[:, 2:3]) < 0.7
            wrap = np.arctan2(local[..., 1], local[..., 0]) / (2 * np.pi) + 0.5
            seam = (wrap.max(1, keepdims=True) - wrap.min(1, keepdims=True)) > 0.5
            wrap = np.where(seam & (wrap < 0.5), wrap + 1.0, wrap)  # no triangle spans the seam
            u = np.where(side, wrap, (local[..., 0] / size[0] + 0.5) * 0.25)
            v = np.where(
                side, 0.5 - local[..., 2] / size[2], (local[..., 1] / size[0] + 0.5) * 0.12
            )
        n_world = n_local @ part.T_world_local[:3, :3].T
        light = np.stack([self._light(world[:, k], n_world) for k in range(3)], 1)
        return np.stack([u, v, light], -1)

    def _light(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Lambertian light at world points with unit normals (either side is lit alike)."""
        sun = np.array([0.35, 0.55, 0.76])
        fill = np.array([-0.62, -0.25, 0.74])
        shade = 0.28 + 0.3 * np.abs(normals @ sun) + 0.15 * np.abs(normals @ fill)
        shade += 0.1 * (0.5 + 0.5 * np.abs(normals[:, 2]))
        for light in self.lights:  # a ceiling lamp per room: brighter near it, facing it
            to_light = light - points
            dist2 = np.einsum("ij,ij->i", to_light, to_light)
            facing = np.abs(np.einsum("ij,ij->i", normals, to_light)) / np.sqrt(dist2)
            shade += 0.45 * facing / (1.0 + dist2 / 4.0)
        return np.clip(shade, 0.0, 1.6)

    def camera_rays(self, camera: CameraModel) -> np.ndarray:
        """Per-pixel ray directions (H*W x 3, camera frame, z = 1) through the camera model."""
        if camera not in self._rays_cache:
            k = camera.intrinsics
            u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
            xy = camera.normalized_from_pixels(np.stack([u.ravel(), v.ravel()], 1))
            rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
            self._rays_cache[camera] = rays.astype(np.float32)
            self._inverse_norms[camera] = (1.0 / np.linalg.norm(rays, axis=1)).astype(np.float32)
        return self._rays_cache[camera]

    def _cast(self, scene, origin: np.ndarray, directions: np.ndarray):
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = directions
        return scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)

    def render(
        self, T_world_cam: np.ndarray, camera: CameraModel, exposure: float = 1.0
    ) -> RenderedView:
        k = camera.intrinsics
        rays = self.camera_rays(camera)
        dirs = rays @ T_world_cam[:3, :3].T.astype(np.float32)
        hit = self._cast(self.scene, T_world_cam[:3, 3], dirs)
        geometry = hit["geometry_ids"].numpy()
        t = hit["t_hit"].numpy()
        miss = geometry == MISS
        # Work on every pixel and blank the misses afterwards: cheaper than compacting arrays.
        g = np.where(miss, 0, geometry).astype(np.intp)
        depth = np.where(miss, 0.0, t).astype(np.float32)  # z = t because every ray has z = 1
        normals = hit["primitive_normals"].numpy()
        cos = np.abs(np.einsum("ij,ij->i", normals, dirs)) * self._inverse_norms[camera]
        tri = self.first_triangle[g] + np.where(miss, 0, hit["primitive_ids"].numpy())
        bary = hit["primitive_uvs"].numpy()
        b1, b2 = np.ascontiguousarray(bary[:, 0]), np.ascontiguousarray(bary[:, 1])
        u, v, light = (c0[tri] + b1 * e1[tri] + b2 * e2[tri] for c0, e1, e2 in self.corner_terms)
        colour = self._albedo(tri, u, v) * (light * np.float32(exposure))[:, None]
        colour[miss] = 0.0
        instance = np.where(miss, 0, self.instance_of[g]).astype(np.uint16)
        instance = instance.reshape(k.height, k.width)
        return RenderedView(
            rgb=colour.reshape(k.height, k.width, 3),
            depth_m=depth.reshape(k.height, k.width),
            cos_incidence=cos.reshape(k.height, k.width),
            instance=instance,
            footprint_px=self._footprints(instance, T_world_cam, camera, dirs),
        )

    def _albedo(self, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        tex = self.texture_of[tri]
        widths = self.atlas_widths[tex]
        n_tex, height, stride, _ = self.atlas.shape
        iu = np.minimum(((u - np.floor(u)) * widths).astype(np.intp), widths - 1)
        iv = np.minimum(((v - np.floor(v)) * height).astype(np.intp), height - 1)
        flat = (tex * height + iv) * stride + iu
        return self._atlas_rows[flat].astype(np.float32)

    def _footprints(self, instance, T_world_cam, camera, dirs) -> dict[int, int]:
        k = camera.intrinsics
        present = np.unique(instance)
        out = {}
        for iid in present[present > 0]:
            rows, cols = self._footprint_window(int(iid), T_world_cam, camera)
            idx = (rows[:, None] * k.width + cols[None, :]).ravel()
            hit = self._cast(self.object_scenes[int(iid)], T_world_cam[:3, 3], dirs[idx])
            out[int(iid)] = int((hit["geometry_ids"].numpy() != MISS).sum())
        return out

    def _footprint_window(self, iid: int, T_world_cam, camera: CameraModel):
        """Pixel rows and columns that can see instance ``iid`` (its projected bounding box)."""
        k = camera.intrinsics
        corners = self.object_corners[iid]
        cam = (corners - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        if (cam[:, 2] < 0.05).any() or camera.has_distortion:
            return np.arange(k.height), np.arange(k.width)
        uv = cam[:, :2] / cam[:, 2:] * [k.fx, k.fy] + [k.cx, k.cy]
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
        return np.arange(max(v0, 0), min(v1, k.height - 1) + 1), np.arange(
            max(u0, 0), min(u1, k.width - 1) + 1
        )


def visible_boxes(
    instance: np.ndarray, min_pixels: int
) -> dict[int, tuple[int, int, int, int, int]]:
    """Per instance in the mask: (xmin, ymin, xmax, ymax inclusive, pixel count) of what is seen."""
    slices = ndimage.find_objects(instance)
    counts = np.bincount(instance.ravel())
    out = {}
    for iid, sl in enumerate(slices, start=1):
        if sl is None or counts[iid] < min_pixels:
            continue
        out[iid] = (sl[1].start, sl[0].start, sl[1].stop - 1, sl[0].stop - 1, int(counts[iid]))
    return out
