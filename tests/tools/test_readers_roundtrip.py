"""A synthetic world written to disk reads back through both readers as the renderer made it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mapping.camera import CameraModel
from mapping.geometry import project
from mapping.readers import open_sequence
from tests.conftest import exact_synth_config, tiny_synth_config
from tools.synth.world import build_world, camera_model, generate_world


@pytest.mark.parametrize("scene", ["trajectory_1", "grid_1", "trajectory_2", "grid_2"])
def test_both_readers_give_the_same_poses_and_boxes(tiny_world, scene):
    avd = open_sequence(tiny_world / scene, "avd")
    tum = open_sequence(tiny_world / scene, "tum")
    assert len(avd) == len(tum) > 0
    assert avd.intrinsics == tum.intrinsics
    assert avd.names == tum.names
    for i in range(len(avd)):
        assert np.abs(avd.pose(i) - tum.pose(i)).max() < 1e-9
        assert avd.boxes(i) == tum.boxes(i)
    frame_a, frame_t = avd.frame(len(avd) // 2), tum.frame(len(tum) // 2)
    np.testing.assert_array_equal(frame_a.rgb, frame_t.rgb)
    np.testing.assert_array_equal(frame_a.depth_m, frame_t.depth_m)


def test_poses_match_what_was_rendered(tiny_world):
    record = json.loads((tiny_world / "world.json").read_text())
    world = build_world(tiny_synth_config())
    assert record["seed"] == world.cfg.seed
    capture = world.capture(1, "grid")
    seq = open_sequence(tiny_world / "grid_1")
    assert len(seq) == len(capture.T_world_cam)
    for i, T in enumerate(capture.T_world_cam):
        assert np.abs(seq.pose(i) - T).max() < 1e-9


def test_world_points_project_onto_the_pixels_that_saw_them(exact_world):
    """The pose convention: K and T_world_cam as read put a rendered point back on its pixel."""
    world = build_world(exact_synth_config())
    renderer = world.renderer(1)
    camera = camera_model(world.cfg)
    rng = np.random.default_rng(1)
    for fmt in ("avd", "tum"):
        seq = open_sequence(exact_world / "trajectory_1", fmt)
        for i in (0, len(seq) // 2, len(seq) - 1):
            T = seq.pose(i)
            rays = renderer.camera_rays(camera)
            pixels = rng.choice(len(rays), 200, replace=False)
            dirs = rays[pixels] @ T[:3, :3].T
            hit = renderer._cast(renderer.scene, T[:3, 3], dirs)["t_hit"].numpy()
            seen = np.isfinite(hit)
            points = T[:3, 3] + dirs[seen] * hit[seen, None]
            uv, z = project(seq.intrinsics.K, T, points)
            w = camera.intrinsics.width
            expected = np.stack([pixels[seen] % w, pixels[seen] // w], 1)
            assert (z > 0).all()
            assert np.abs(uv - expected).max() < 0.5


def test_depth_read_back_is_the_rendered_depth(exact_world):
    world = build_world(exact_synth_config())
    renderer = world.renderer(1)
    seq = open_sequence(exact_world / "grid_1")
    frame = seq.frame(5)
    view = renderer.render(frame.T_world_cam, camera_model(world.cfg))
    valid = frame.depth_m > 0
    assert valid.mean() > 0.5
    # Millimetre storage: within half a millimetre of the exact depth.
    assert np.abs(frame.depth_m[valid] - view.depth_m[valid]).max() <= 0.0005 + 1e-6


def test_boxes_come_from_the_visible_instance_pixels(exact_world):
    seq = open_sequence(exact_world / "grid_1")

    counted = 0
    for i in range(len(seq)):
        stem = seq.names[i][:13]
        mask = cv2.imread(str(exact_world / "grid_1" / "instance_masks" / f"{stem}05.png"), -1)
        for box in seq.boxes(i):
            ys, xs = np.nonzero(mask == box.instance_id)
            assert box.box_xyxy_px == (xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0)
            assert 0.0 < box.visibility <= 1.0
            assert box.category in ("can", "bottle", "box", "soap", "other")
            counted += 1
    assert counted > 0


def test_distorted_capture_reads_back_as_the_pinhole_render(tmp_path):
    """Undistortion on read: a distorted render, read back, matches the pinhole render."""
    distortion = [-0.25, 0.08, 0.001, -0.0015]
    cfg = tiny_synth_config(
        scans=1,
        captures=["grid"],
        grid={"frames": 12},
        depth_noise={"enabled": False},
        colour_noise={"enabled": False},
        jpeg_quality=100,
        camera={"width": 320, "height": 240, "fx": 262.5, "fy": 262.5, "model": "OPENCV",
                "distortion": distortion},
    )  # fmt: skip
    generate_world(tmp_path / "w", cfg)
    world = build_world(cfg)
    renderer = world.renderer(1)
    pinhole = CameraModel(camera_model(cfg).intrinsics)
    for fmt in ("avd", "tum"):
        seq = open_sequence(tmp_path / "w" / "grid_1", fmt)
        assert seq.camera.model == "OPENCV"
        assert seq.camera.distortion == pytest.approx(distortion)
        for i in (0, 4, 8):
            frame = seq.frame(i)
            truth = renderer.render(frame.T_world_cam, pinhole)
            inner = np.s_[24:-24, 32:-32]
            got = frame.rgb[inner].astype(float)
            want = np.clip(truth.rgb[inner], 0, 255)
            assert np.median(np.abs(got - want)) < 4.0
            raw = open_sequence(tmp_path / "w" / "grid_1", fmt, undistort=False).frame(i)
            assert np.median(np.abs(raw.rgb[inner].astype(float) - want)) > np.median(
                np.abs(got - want)
            )
            d, t = frame.depth_m[inner], truth.depth_m[inner]
            both = (d > 0) & (t > 0)
            assert both.mean() > 0.9
            assert np.median(np.abs(d[both] - t[both])) < 0.01


def test_resized_read_scales_intrinsics_and_boxes(tiny_world):
    full = open_sequence(tiny_world / "grid_1")
    half = open_sequence(tiny_world / "grid_1", resize_width=80)
    assert (half.intrinsics.width, half.intrinsics.height) == (80, 60)
    assert half.intrinsics.fx == pytest.approx(full.intrinsics.fx / 2)
    frame = half.frame(0)
    assert frame.rgb.shape == (60, 80, 3) and frame.depth_m.shape == (60, 80)
    for i in range(len(full)):
        for a, b in zip(full.boxes(i), half.boxes(i)):
            assert b.box_xyxy_px == pytest.approx(tuple(v / 2 for v in a.box_xyxy_px))
