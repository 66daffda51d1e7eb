"""TSDF fusion of posed RGB-D frames into one coloured surface map, with Open3D's VoxelBlockGrid.

The grid is sparse: space is cut into blocks of ``block_resolution``^3 voxels and only blocks
near an observed surface are allocated, in a hash map of ``block_count`` blocks that Open3D grows
on its own when a frame needs more (seen here: 10 blocks grew to 48 in one frame; it reallocates
to at least twice the capacity and rehashes, so old and new buffers briefly coexist, about three
times the old size; on a GPU that peak is what runs out of memory first). Size ``block_count``
for the scene so that growth stays rare.

Memory: each voxel holds a float32 TSDF, a uint16 weight and a uint16 RGB colour (stored x 255),
12 bytes, so a block of 16^3 voxels is 48 KiB, and the grid preallocates ``block_count`` blocks
(the default 16384: 0.75 GiB; Open3D zeroes it, so it is resident at once). A house of four
5 m x 5 m rooms has about 450 m^2 of surface (floors, 2.5 m walls, both sides of inner walls,
furniture); at 2 cm a block is 32 cm on a side and a surface with its truncation band touches
about 1.5 layers of blocks: 450 / 0.32^2 x 1.5 = 6,600 blocks if every surface were seen. A
300-view grid scan of a synthetic four-room house (9.5 m x 7.7 m) allocated 2,508 blocks. The
default leaves room for real sensors' noise and larger homes; small scenes should pass less.

Open3D conventions this module hides: ``integrate`` and ``compute_unique_block_coordinates``
take the *extrinsic* ``T_cam_world`` (world to camera), not ``T_world_cam``; float depth must be
paired with a float colour image (uint16 depth with uint8 colour is the other accepted pair);
and a voxel looks up the depth pixel ``floor(u), floor(v)`` of its projection, i.e. Open3D puts
pixel centres at ``+0.5``, while ssod puts them at integers: the principal point handed to Open3D
is shifted by half a pixel to compensate.
"""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from mapping.errors import NO_SPACE, NO_SPACE_PROBLEM, InputError
from mapping.frame import Frame
from mapping.geometry import inverse, rigidity_problem

# Voxels seen in more frames than this form the extracted surface (Open3D compares with >):
# a surface seen only once is more often a noise sliver than a real one.
DEFAULT_WEIGHT_THRESHOLD = 1.0

_EMPTY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
    "property float z\nend_header\n"
)


def open3d_device(name: str = "auto") -> o3c.Device:
    """The Open3D device for ``name``: ``auto`` (CUDA:0 when Open3D sees CUDA, else CPU:0),
    ``cpu``, ``cuda`` or an explicit ``"CPU:0"`` / ``"CUDA:1"``."""
    key = name.strip().lower()
    if key == "auto":
        key = "cuda" if o3c.cuda.is_available() else "cpu"
    if key in ("cpu", "cuda"):
        key += ":0"
    return o3c.Device(key.upper())


class TsdfMap:
    """A truncated signed distance field of a scene, fused from posed RGB-D frames.

    ``voxel_size_m`` is the voxel edge (m); the truncation distance is ``sdf_trunc_voxels``
    voxels (default 4 x 2 cm = 8 cm): observations update only voxels within that distance in
    front of or behind the measured surface, so it must exceed the depth noise. Depth beyond
    ``depth_max_m`` is ignored. ``block_count`` is the initial capacity in blocks (see the module
    docstring for growth and memory). ``device`` is ``auto``, ``cpu``, ``cuda`` or an Open3D
    device string.
    """

    def __init__(
        self,
        *,
        voxel_size_m: float = 0.02,
        sdf_trunc_voxels: float = 4,
        block_resolution: int = 16,
        block_count: int = 16384,
        depth_max_m: float = 4.0,
        device: str = "auto",
    ) -> None:
        if voxel_size_m <= 0 or sdf_trunc_voxels <= 0 or depth_max_m <= 0:
            raise ValueError("voxel_size_m, sdf_trunc_voxels and depth_max_m must be positive")
        self.voxel_size_m = float(voxel_size_m)
        self.sdf_trunc_voxels = float(sdf_trunc_voxels)
        self.depth_max_m = float(depth_max_m)
        self.device = open3d_device(device)
        self.integrated_frames = 0
        self.skipped_frames = 0
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
            attr_channels=((1,), (1,), (3,)),
            voxel_size=self.voxel_size_m,
            block_resolution=int(block_resolution),
            block_count=int(block_count),
            device=self.device,
        )

    @property
    def sdf_trunc_m(self) -> float:
        """The truncation distance in metres."""
        return self.voxel_size_m * self.sdf_trunc_voxels

    @property
    def active_blocks(self) -> int:
        """Blocks allocated so far (each ``block_resolution``^3 voxels)."""
        return int(self._grid.hashmap().size())

    def integrate(
        self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
    ) -> None:
        """Fuse one frame: ``rgb`` uint8 HxWx3, ``depth_m`` float32 HxW metres (0 = invalid),
        ``K`` the 3x3 pinhole matrix (pixel centres at integers), ``T_world_cam`` 4x4."""
        depth_m, K, T_world_cam = _checked_frame(rgb, depth_m, K, T_world_cam)
        if not ((depth_m > 0) & (depth_m <= self.depth_max_m)).any():
            self.skipped_frames += 1  # nothing to fuse; Open3D would abort on it
            return
        depth = o3d.t.geometry.Image(o3c.Tensor.from_numpy(depth_m).to(self.device))
        # Float depth takes a float colour; the uint16 colour voxels store it x 255. NumPy
        # makes it (the same float32 quotients) ~70x faster than Open3D's tensor ops on CPU.
        colour = np.ascontiguousarray(rgb, dtype=np.float32)  # a copy: uint8 in
        colour /= np.float32(255.0)
        color = o3d.t.geometry.Image(o3c.Tensor.from_numpy(colour).to(self.device))
        intrinsic = o3c.Tensor(_open3d_intrinsic(K), o3c.float64)
        extrinsic = o3c.Tensor(inverse(T_world_cam), o3c.float64)  # Open3D wants T_cam_world
        blocks = self._grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, 1.0, self.depth_max_m, self.sdf_trunc_voxels
        )
        self._grid.integrate(
            blocks,
            depth,
            color,
            intrinsic,
            extrinsic,
            1.0,
            self.depth_max_m,
            self.sdf_trunc_voxels,
        )
        self.integrated_frames += 1

    def integrate_frame(self, frame: Frame) -> None:
        """Fuse a ``mapping.frame.Frame``; it must carry a pose."""
        if frame.T_world_cam is None:
            raise ValueError(f"frame {frame.index} ({frame.name}) has no pose to fuse it with")
        self.integrate(frame.rgb, frame.depth_m, frame.intrinsics.K, frame.T_world_cam)

    def point_cloud(
        self, weight_threshold: float = DEFAULT_WEIGHT_THRESHOLD
    ) -> o3d.geometry.PointCloud:
        """The zero crossings of the TSDF as a legacy cloud in world coordinates (m), with
        colours (0..1) and normals (the TSDF gradient, pointing out of the surface).

        Only voxels with weight > ``weight_threshold`` (seen in more frames) take part. A surface
        lying exactly on voxel centres (TSDF exactly 0) yields no points: Open3D looks for a
        strict sign change.
        """
        if self.active_blocks == 0:
            return o3d.geometry.PointCloud()
        return _sorted_cloud(self._grid.extract_point_cloud(weight_threshold).cpu().to_legacy())

    def mesh(self, weight_threshold: float = DEFAULT_WEIGHT_THRESHOLD) -> o3d.geometry.TriangleMesh:
        """The TSDF's zero level set by marching cubes, legacy, in world coordinates (m), with
        vertex colours (0..1) and unit vertex normals."""
        if self.active_blocks == 0:
            return o3d.geometry.TriangleMesh()
        mesh = _sorted_mesh(self._grid.extract_triangle_mesh(weight_threshold).cpu().to_legacy())
        if not mesh.has_vertex_normals():
            mesh.compute_vertex_normals()
        return mesh

    def write(
        self,
        map_path: str | Path,
        mesh_path: str | Path | None = None,
        weight_threshold: float = DEFAULT_WEIGHT_THRESHOLD,
    ) -> None:
        """Write the point cloud (and the mesh when ``mesh_path`` is given) as binary PLY,
        atomically; an empty map gives a valid PLY with no vertices."""
        write_point_cloud(map_path, self.point_cloud(weight_threshold))
        if mesh_path is not None:
            write_mesh(mesh_path, self.mesh(weight_threshold))


def write_point_cloud(path: str | Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a legacy cloud as binary PLY, atomically."""
    _write_ply(Path(path), cloud, o3d.io.write_point_cloud, cloud.has_points())


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write a legacy triangle mesh as binary PLY, atomically."""
    _write_ply(Path(path), mesh, o3d.io.write_triangle_mesh, mesh.has_vertices())


def _write_ply(path: Path, geometry, writer, non_empty: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Open3D picks the format from the extension, so the temporary name must end in .ply.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp.ply")
    try:
        if non_empty:
            if not writer(str(tmp), geometry, write_ascii=False):
                raise OSError(f"{path}: Open3D could not write the PLY file")
        else:
            # Open3D refuses to write zero vertices; an empty map is still a valid result.
            tmp.write_text(_EMPTY_PLY)
        os.replace(tmp, path)
    except OSError as err:
        if err.errno in NO_SPACE or shutil.disk_usage(path.parent).free < 1 << 20:
            raise InputError(path, NO_SPACE_PROBLEM) from None
        raise
    finally:
        tmp.unlink(missing_ok=True)


def _open3d_intrinsic(K: np.ndarray) -> np.ndarray:
    """``K`` with the principal point moved by half a pixel to Open3D's pixel-centre convention."""
    shifted = np.array(K, dtype=np.float64)
    shifted[0, 2] += 0.5
    shifted[1, 2] += 0.5
    return shifted


def _checked_frame(rgb, depth_m, K, T_world_cam):
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2 or depth_m.dtype != np.float32:
        raise ValueError(f"depth_m must be float32 HxW, got {depth_m.dtype} {depth_m.shape}")
    if rgb.dtype != np.uint8 or rgb.shape != (*depth_m.shape, 3):
        raise ValueError(
            f"rgb must be uint8 {depth_m.shape[0]}x{depth_m.shape[1]}x3, "
            f"got {rgb.dtype} {rgb.shape}"
        )
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    problem = rigidity_problem(T_world_cam)
    if problem:
        raise ValueError(f"T_world_cam is not a rigid transform: {problem}")
    if not np.all(np.isfinite(depth_m)):
        depth_m = np.where(np.isfinite(depth_m), depth_m, np.float32(0.0))
    return np.ascontiguousarray(depth_m), K, np.asarray(T_world_cam, dtype=np.float64)


# The voxel blocks come out in the order threads inserted them into Open3D's hash map: sorting
# by position makes map.ply and mesh.ply the same bytes for the same poses.
def _sorted_cloud(cloud: o3d.geometry.PointCloud) -> o3d.geometry.PointCloud:
    points = np.asarray(cloud.points)
    order = np.lexsort(points.T[::-1])
    out = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[order]))
    if cloud.has_colors():
        out.colors = o3d.utility.Vector3dVector(np.asarray(cloud.colors)[order])
    if cloud.has_normals():
        out.normals = o3d.utility.Vector3dVector(np.asarray(cloud.normals)[order])
    return out


def _sorted_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    vertices = np.asarray(mesh.vertices)
    order = np.lexsort(vertices.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    triangles = rank[np.asarray(mesh.triangles)]
    triangles = triangles[np.lexsort(triangles.T[::-1])]
    # Open3D takes int32 rows in one copy; int64 ones it converts row by row (60x slower).
    triangles = np.ascontiguousarray(triangles, dtype=np.int32)
    out = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices[order]), o3d.utility.Vector3iVector(triangles)
    )
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    if mesh.has_vertex_normals():
        out.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[order])
    return out
