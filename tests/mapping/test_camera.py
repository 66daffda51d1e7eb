from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.camera import MODELS, CameraModel, Rectifier, box_border
from mapping.frame import Intrinsics
from mapping.geometry import box_iou

# AVD Home_001_1's camera: strong distortion, as the design brief quotes it.
AVD_PARAMS = [1049.51, 1092.28, 927.269, 545.76, 0.382444, 0.105826, 0.00086, -0.00143]
COLMAP_EXAMPLES = {
    "SIMPLE_PINHOLE": [30.0, 16.0, 12.0],
    "PINHOLE": [30.0, 31.0, 16.0, 12.0],
    "SIMPLE_RADIAL": [30.0, 16.0, 12.0, 0.05],
    "RADIAL": [30.0, 16.0, 12.0, 0.05, -0.01],
    "OPENCV": [30.0, 31.0, 16.0, 12.0, 0.1, 0.01, 0.001, -0.002],
    "FULL_OPENCV": [30.0, 31.0, 16.0, 12.0, 0.1, 0.01, 0.001, -0.002, 0.003, 0.0, 0.0, 0.0],
    "OPENCV_FISHEYE": [30.0, 31.0, 16.0, 12.0, 0.1, 0.01, 0.001, 0.0001],
}


def avd_camera() -> CameraModel:
    return CameraModel.from_colmap("OPENCV", 1920, 1080, AVD_PARAMS)


@pytest.mark.parametrize("model", MODELS)
def test_colmap_round_trip(model):
    params = COLMAP_EXAMPLES[model]
    camera = CameraModel.from_colmap(model, 32, 24, params)
    assert camera.model == model
    k = camera.intrinsics
    assert (k.fx, k.cx, k.cy) == (30.0, 15.5, 11.5)  # every example has cx, cy = 16, 12
    np.testing.assert_allclose(camera.colmap_params(), params)


def test_colmap_half_pixel_convention():
    camera = CameraModel.from_colmap("PINHOLE", 32, 24, [30, 31, 16, 12])
    assert camera.intrinsics == Intrinsics(32, 24, 30, 31, 15.5, 11.5)


def test_colmap_errors():
    with pytest.raises(ValueError, match="unknown camera model"):
        CameraModel.from_colmap("THIN_PRISM_FISHEYE", 32, 24, [1] * 12)
    with pytest.raises(ValueError, match="takes 4 parameters, got 3"):
        CameraModel.from_colmap("PINHOLE", 32, 24, [1, 2, 3])


def test_intrinsics_resized_keeps_pixel_centres():
    k = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    half = k.resized(16, 12)
    assert (half.fx, half.fy, half.cx, half.cy) == (15.0, 15.0, 7.5, 5.5)
    # The image centre stays the image centre.
    assert (half.cx + 0.5) / 16 == (k.cx + 0.5) / 32


def test_rectifier_without_distortion_or_resize_is_identity():
    camera = CameraModel(Intrinsics(32, 24, 30, 30, 15.5, 11.5))
    r = Rectifier(camera)
    rgb = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(r.rgb(rgb), rgb)
    depth = np.random.default_rng(1).uniform(0, 3, (24, 32)).astype(np.float32)
    np.testing.assert_array_equal(r.depth(depth), depth)
    assert r.box((1.0, 2.0, 10.0, 12.0)) == (1.0, 2.0, 10.0, 12.0)


def test_rectifier_resize_never_invents_depth():
    camera = CameraModel(Intrinsics(64, 48, 60, 60, 31.5, 23.5))
    r = Rectifier(camera, width=16)
    depth = np.zeros((48, 64), np.float32)
    depth[:, 32:] = 2.0  # a sharp edge: averaging would put 1.0 on it
    out = r.depth(depth)
    assert out.shape == (12, 16)
    assert set(np.unique(out)) <= {0.0, 2.0}
    assert r.intrinsics == camera.intrinsics.resized(16, 12)
    assert r.box((0, 0, 64, 48)) == (0.0, 0.0, 16.0, 12.0)


def test_normalized_from_pixels_inverts_projection():
    camera = avd_camera()
    k = camera.intrinsics
    u, v = np.meshgrid(np.linspace(200, 1700, 7), np.linspace(100, 1000, 5))
    xy = (np.stack([u.ravel(), v.ravel()], 1) - [k.cx, k.cy]) / [k.fx, k.fy]
    xy *= 0.8  # stay inside the radius where the distortion is invertible
    pts = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    raw, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k.K, np.array(camera.distortion))
    np.testing.assert_allclose(camera.normalized_from_pixels(raw.reshape(-1, 2)), xy, atol=1e-6)


def distorted_box(camera: CameraModel, rect: Intrinsics, box, n: int = 400):
    """The raw box around the distorted border of a rectified box (as an annotator draws it)."""
    border = box_border(box, n)
    xy = (border - 0.5 - [rect.cx, rect.cy]) / [rect.fx, rect.fy]  # edges -> centres -> rays
    pts = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    raw, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), rect.K, np.array(camera.distortion))
    raw = raw.reshape(-1, 2) + 0.5
    return (raw[:, 0].min(), raw[:, 1].min(), raw[:, 0].max(), raw[:, 1].max())


@pytest.mark.parametrize("width", [None, 480])
def test_box_undistortion_lands_on_the_original(width):
    camera = avd_camera()
    r = Rectifier(camera, width=width)
    s = r.intrinsics.width / 1920
    box = tuple(np.array([880.0, 480.0, 1000.0, 600.0]) * s)  # near the centre: little bending
    raw = np.array(distorted_box(camera, r.intrinsics, box)) / s  # boxes come at full size
    np.testing.assert_allclose(r.box(tuple(raw)), box, atol=0.5)


def test_box_undistortion_corrects_edge_boxes():
    camera = avd_camera()
    r = Rectifier(camera)
    box = np.array([1300.0, 700.0, 1500.0, 900.0])  # off-centre: tens of pixels of distortion
    raw = distorted_box(camera, r.intrinsics, box)
    back = r.box(raw)
    assert np.abs(np.array(raw) - box).max() > 50
    # Following the bent border makes the box grow (the box of a box), but it covers the
    # original and fits it far better than the raw box does.
    assert back[0] <= box[0] + 0.5 and back[1] <= box[1] + 0.5
    assert back[2] >= box[2] - 0.5 and back[3] >= box[3] - 0.5
    assert box_iou(back, box)[0, 0] > 0.7
    assert box_iou(raw, box)[0, 0] < 0.5


def test_image_undistortion_moves_a_dot_to_its_pinhole_position():
    camera = avd_camera()
    r = Rectifier(camera, width=480)
    rect, raw_k = r.intrinsics, r.scaled.intrinsics
    target = np.array([380.0, 200.0])  # pixel-centre coordinates in the rectified image
    xy = (target - [rect.cx, rect.cy]) / [rect.fx, rect.fy]
    raw, _ = cv2.projectPoints(
        np.array([[*xy, 1.0]]), np.zeros(3), np.zeros(3), raw_k.K, np.array(camera.distortion)
    )
    # Draw a smooth blob at the raw position, at full resolution, then rectify.
    cu, cv = (raw.reshape(2) + 0.5) * (1920 / 480) - 0.5
    u, v = np.meshgrid(np.arange(1920), np.arange(1080))
    blob = 255 * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * 8.0**2))
    image = np.repeat(blob[:, :, None], 3, axis=2).astype(np.uint8)
    out = r.rgb(image)[:, :, 0].astype(np.float64)
    assert out.shape == (270, 480)
    w = np.clip(out - 20, 0, None)
    vv, uu = np.mgrid[0 : out.shape[0], 0 : out.shape[1]]
    centroid = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
    np.testing.assert_allclose(centroid, target, atol=0.5)


def test_fisheye_rectifier_runs():
    camera = CameraModel.from_colmap("OPENCV_FISHEYE", 32, 24, COLMAP_EXAMPLES["OPENCV_FISHEYE"])
    r = Rectifier(camera)
    assert r.rgb(np.zeros((24, 32, 3), np.uint8)).shape == (24, 32, 3)
    assert r.depth(np.ones((24, 32), np.float32)).shape == (24, 32)
    box = r.box((10.0, 8.0, 20.0, 16.0))
    assert box is not None and box_iou(box, (10.0, 8.0, 20.0, 16.0))[0, 0] > 0.8


def test_undistort_false_keeps_raw_pixels():
    r = Rectifier(avd_camera(), width=192, undistort=False)
    assert r.box((0.0, 0.0, 1920.0, 1080.0)) == (0.0, 0.0, 192.0, 108.0)
