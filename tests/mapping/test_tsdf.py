from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest

from mapping.readers import open_sequence
from mapping.tsdf import TsdfMap, open3d_device

W, H = 160, 120
K = np.array([[131.25, 0.0, 79.5], [0.0, 131.25, 59.5], [0.0, 0.0, 1.0]])
# Off the 2 cm voxel lattice on purpose: a face exactly on voxel centres has TSDF exactly 0 there,
# which Open3D's strict sign-change test turns into no points at all.
BOX_LO = np.array([0.013, -0.207, 0.031])
BOX_HI = BOX_LO + [0.6, 0.4, 0.5]
GREY = np.full((H, W, 3), 128, dtype=np.uint8)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target``, world z up."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
    T[:3, 3] = eye
    return T


def box_views() -> list[np.ndarray]:
    """Eight views 1.6 m from the box centre, four azimuths above it and four below:
    every face is seen from four of them."""
    centre = (BOX_LO + BOX_HI) / 2
    poses = []
    for elevation in np.radians([35.0, -35.0]):
        for azimuth in np.radians([45.0, 135.0, 225.0, 315.0]):
            direction = [
                np.cos(azimuth) * np.cos(elevation),
                np.sin(azimuth) * np.cos(elevation),
                np.sin(elevation),
            ]
            poses.append(look_at(centre + 1.6 * np.array(direction), centre))
    return poses


def render_depth(scene: o3d.t.geometry.RaycastingScene, T_world_cam: np.ndarray) -> np.ndarray:
    """Exact z-depth (float32 HxW, 0 = miss), one ray through each integer pixel centre."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    # Camera-frame directions with z = 1, so the hit distance along them is the depth.
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_world = rays_cam.reshape(-1, 3) @ T_world_cam[:3, :3].T
    origins = np.broadcast_to(T_world_cam[:3, 3], rays_world.shape)
    rays = o3c.Tensor(np.concatenate([origins, rays_world], axis=1).astype(np.float32))
    t_hit = scene.cast_rays(rays)["t_hit"].numpy().reshape(H, W)
    return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)


def box_map(**kwargs) -> TsdfMap:
    scene = o3d.t.geometry.RaycastingScene()
    box = o3d.t.geometry.TriangleMesh.create_box(*(BOX_HI - BOX_LO)).translate(BOX_LO)
    scene.add_triangles(box)
    tsdf = TsdfMap(device="cpu", **{"block_count": 256, **kwargs})
    for T in box_views():
        tsdf.integrate(GREY, render_depth(scene, T), K, T)
    return tsdf


def distance_to_box(points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of each point to the box surface."""
    outside = np.linalg.norm(np.maximum(np.maximum(BOX_LO - points, points - BOX_HI), 0), axis=1)
    inside = np.all((points >= BOX_LO) & (points <= BOX_HI), axis=1)
    depth_inside = np.minimum(points - BOX_LO, BOX_HI - points).min(axis=1)
    return np.where(inside, depth_inside, outside)


def face_coverage(points: np.ndarray, axis: int, plane: float, tolerance: float) -> float:
    """Share of 4 cm cells of a box face holding at least one point near that face."""
    a, b = [i for i in range(3) if i != axis]
    cell = 0.04
    near = np.abs(points[:, axis] - plane) <= tolerance
    uv = (points[near][:, [a, b]] - BOX_LO[[a, b]]) / cell
    shape = np.floor((BOX_HI[[a, b]] - BOX_LO[[a, b]]) / cell).astype(int)
    uv = uv[np.all((uv >= 0) & (uv < shape), axis=1)].astype(int)
    hit = np.zeros(shape, dtype=bool)
    hit[uv[:, 0], uv[:, 1]] = True
    return float(hit.mean())


def test_fused_box_surface_lies_on_the_box_and_covers_every_face():
    tsdf = box_map()
    cloud = tsdf.point_cloud()
    points = np.asarray(cloud.points)
    assert tsdf.integrated_frames == 8
    assert len(points) > 3000
    distance = distance_to_box(points)
    # Projective TSDF swells convex edges: a voxel just past an edge, hidden behind the box in
    # one view, is fused as "behind the surface". The swelling is bounded by the truncation.
    assert distance.max() <= tsdf.sdf_trunc_m
    # Away from the edges every point lies on a face, far inside one voxel. A half-pixel error in
    # the camera model (or a wrong pose direction) breaks this bound.
    to_bounds = np.sort(np.minimum(np.abs(points - BOX_LO), np.abs(points - BOX_HI)), axis=1)
    face_interior = to_bounds[:, 1] > tsdf.sdf_trunc_m
    assert face_interior.sum() > 1000
    assert distance[face_interior].max() <= tsdf.voxel_size_m / 4
    assert np.mean(distance <= tsdf.voxel_size_m) > 0.75
    for axis in range(3):
        for plane in (BOX_LO[axis], BOX_HI[axis]):
            assert face_coverage(points, axis, plane, tsdf.voxel_size_m) > 0.95, (axis, plane)
    assert cloud.has_colors() and cloud.has_normals()
    np.testing.assert_allclose(np.asarray(cloud.colors), 128 / 255, atol=1 / 255)


def test_mesh_is_coloured_with_normals_and_on_the_box():
    tsdf = box_map()
    mesh = tsdf.mesh()
    vertices = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    assert mesh.has_vertex_normals() and mesh.has_vertex_colors()
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(mesh.vertex_normals), axis=1), 1, atol=1e-3
    )
    assert distance_to_box(vertices).max() <= tsdf.sdf_trunc_m


def test_the_block_table_grows_past_its_initial_capacity():
    grown = box_map(block_count=4)
    assert grown.active_blocks > 4
    reference = box_map()
    assert len(grown.point_cloud().points) == len(reference.point_cloud().points)


def test_grid_scan_of_a_tiny_world_fuses_into_a_map(tiny_world, tmp_path):
    sequence = open_sequence(tiny_world / "grid_1")
    tsdf = TsdfMap(device="cpu", block_count=2048)
    for frame in sequence:
        tsdf.integrate_frame(frame)
    cloud = tsdf.point_cloud()
    points = np.asarray(cloud.points)
    assert tsdf.integrated_frames == len(sequence)
    assert len(points) > 20_000
    # The house: floor at z = 0, walls 2.5 m high.
    assert points[:, 2].min() > -0.1 and points[:, 2].max() < 2.6
    tsdf.write(tmp_path / "map.ply", tmp_path / "mesh.ply")
    assert len(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points) == len(points)
    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply")).triangles) > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply", "mesh.ply"]


def test_an_empty_map_writes_valid_empty_files(tmp_path):
    tsdf = TsdfMap(device="cpu", block_count=16)
    assert len(tsdf.point_cloud().points) == 0 and len(tsdf.mesh().vertices) == 0
    tsdf.write(tmp_path / "map.ply", tmp_path / "mesh.ply")
    assert len(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply", "mesh.ply"]


def test_auto_device_picks_cuda_when_present(monkeypatch):
    monkeypatch.setattr(o3c.cuda, "is_available", lambda: True)
    assert open3d_device("auto") == o3c.Device("CUDA:0")
    monkeypatch.setattr(o3c.cuda, "is_available", lambda: False)
    assert open3d_device("auto") == o3c.Device("CPU:0")
    assert open3d_device("cuda") == o3c.Device("CUDA:0")
    assert open3d_device("CPU:0") == o3c.Device("CPU:0")


def test_cpu_path_works_here():
    tsdf = TsdfMap(block_count=16)  # device="auto"
    if not o3c.cuda.is_available():
        assert tsdf.device == o3c.Device("CPU:0")
    depth = np.full((H, W), 1.234, dtype=np.float32)
    tsdf.integrate(GREY, depth, K, np.eye(4))
    tsdf.integrate(GREY, depth, K, np.eye(4))
    points = np.asarray(tsdf.point_cloud().points)
    np.testing.assert_allclose(points[:, 2], 1.234, atol=1e-3)


@pytest.mark.parametrize(
    "rgb, depth, pose",
    [
        (GREY[:, :, 0], np.ones((H, W), np.float32), np.eye(4)),
        (GREY, np.ones((H, W), np.float64), np.eye(4)),
        (GREY, np.ones((H, W + 1), np.float32), np.eye(4)),
        (GREY, np.ones((H, W), np.float32), np.diag([2.0, 1.0, 1.0, 1.0])),
    ],
)
def test_bad_frames_are_refused(rgb, depth, pose):
    with pytest.raises(ValueError):
        TsdfMap(device="cpu", block_count=16).integrate(rgb, depth, K, pose)
