"""The odometry's pyramid: Open3D's conventions, computed so that it repeats."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from mapping.pyramid import pyrdown_depth, pyrdown_intensity, rgbd_pyramid, sobel

NAN = np.float32(np.nan)


def _o3d(image: np.ndarray) -> o3d.t.geometry.Image:
    return o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(image, dtype=np.float32)))


def test_intensity_pyrdown_is_open3ds_gaussian_then_every_other_pixel():
    image = np.random.default_rng(0).random((48, 64), dtype=np.float32)
    blurred = _o3d(image).filter_gaussian(5, 1.0).as_tensor().numpy()[..., 0]
    half = pyrdown_intensity(image)
    assert half.shape == (24, 32)
    np.testing.assert_allclose(half, blurred[::2, ::2], atol=1e-6)


def test_intensity_pyrdown_halves_odd_sizes_down():
    assert pyrdown_intensity(np.zeros((49, 65), np.float32)).shape == (24, 32)


def test_sobel_matches_open3ds_filter_sobel_nan_included():
    image = np.random.default_rng(1).random((40, 56), dtype=np.float32) * 3 + 0.5
    image[10:14, 20:26] = NAN
    theirs = [g.as_tensor().numpy()[..., 0] for g in _o3d(image).filter_sobel()]
    for ours, ref in zip(sobel(image), theirs):
        np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
        np.testing.assert_allclose(ours, ref, atol=1e-5, equal_nan=True)


def test_sobel_of_a_ramp_is_eight_times_its_slope():
    ramp = np.tile(np.arange(20, dtype=np.float32) * 0.5, (10, 1))
    dx, dy = sobel(ramp)
    np.testing.assert_allclose(dx[:, 1:-1], 4.0)  # 8 x 0.5 per pixel
    np.testing.assert_allclose(dy, 0.0)


def test_depth_pyrdown_keeps_a_slope_and_averages_each_side_of_a_step_alone():
    slope = np.tile(2.0 + 0.01 * np.arange(16, dtype=np.float32), (16, 1))
    half = pyrdown_depth(slope, 0.14)  # a symmetric kernel keeps a plane where it fits whole
    np.testing.assert_allclose(half[1:-1, 1:-1], slope[::2, ::2][1:-1, 1:-1], atol=1e-6)
    depth = np.full((16, 16), 2.0, np.float32)
    depth[:, 8:] = 3.0  # a step of 1 m, beyond the 0.14 m gate
    half = pyrdown_depth(depth, 0.14)
    np.testing.assert_array_equal(half[:, :4], 2.0)
    np.testing.assert_array_equal(half[:, 4:], 3.0)


def test_depth_pyrdown_weights_the_binomial_kernel_over_valid_neighbours():
    depth = np.full((10, 10), 2.0, np.float32)
    depth[4, 5] = 2.1  # a neighbour of the even pixel (4, 4) at dx = 1: weight 6 * 4 / 256
    depth[4, 3] = NAN  # an invalid one: left out of the weights
    w_near, w_valid = 6 * 4 / 256, 1 - 6 * 4 / 256  # one neighbour's weight, all valid ones'
    expected = (2.1 * w_near + 2.0 * (w_valid - w_near)) / w_valid
    assert np.isclose(pyrdown_depth(depth, 0.14)[2, 2], expected, atol=1e-6)


def test_depth_pyrdown_is_invalid_where_the_centre_is():
    depth = np.full((8, 8), 2.0, np.float32)
    depth[2, 2] = NAN
    half = pyrdown_depth(depth, 0.14)
    assert np.isnan(half[1, 1]) and np.isfinite(np.delete(half.ravel(), 5)).all()


def test_rgbd_pyramid_is_coarsest_first_with_halved_intrinsics_and_clipped_depth():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    depth = np.full((64, 96), 2.0, np.float32)
    depth[0, 0], depth[0, 2], depth[0, 4], depth[0, 6] = 0.0, 6.0, 4.9, 5.0
    K = np.array([[80.0, 0, 47.5], [0, 80.0, 31.5], [0, 0, 1]])
    levels = rgbd_pyramid(rgb, depth, K, levels=3, depth_max_m=5.0, depth_diff_m=0.07)
    assert [lv.depth_m.shape for lv in levels] == [(16, 24), (32, 48), (64, 96)]
    np.testing.assert_allclose(levels[0].K, [[20.0, 0, 11.875], [0, 20.0, 7.875], [0, 0, 1]])
    finest = levels[-1]
    assert np.isnan(finest.depth_m[[0, 0, 0], [0, 2, 6]]).all()  # 0, beyond and at the max
    assert finest.depth_m[0, 4] == np.float32(4.9)
    gray = _o3d(rgb.astype(np.float32) / 255).rgb_to_gray().as_tensor().numpy()[..., 0]
    np.testing.assert_allclose(finest.intensity, gray, atol=1e-6)
