"""The image pyramid RGB-D odometry aligns on, built the same way on every run.

Open3D's ``rgbd_odometry_multi_scale`` builds its pyramid with ``Image.PyrDown``, which on the
CPU rounds a few border pixels one way or the other by where its buffers happen to lie (Open3D
0.20: one 320x240 image pyramided 200 times, other images allocated in between, came out
different in the last bit in 198 of them), and Gauss-Newton and the pose graph carry that
last bit into millimetres: the same frames gave other poses from run to run (``ssod map`` on a
30-frame tour, 12 runs in one process: 12 different trajectories). This module builds the
pyramid Open3D builds, by its conventions (intensity: 5x5 Gaussian of sigma 1 with replicated
borders, then every other pixel; depth: the ICPCUDA rule Open3D follows; gradients: 3x3 Sobel
with replicated borders), with OpenCV and NumPy, whose results repeat (the same 12 runs: one
trajectory). At an odd size a level here keeps the even pixels, which halving K assumes;
Open3D's resize picks others there.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Open3D's PyrDownDepth weights: the binomial 5-tap kernel, as an outer product.
_BINOMIAL = np.array([1, 4, 6, 4, 1], dtype=np.float32) / 16
_WEIGHTS_5X5 = np.outer(_BINOMIAL, _BINOMIAL)


@dataclass(frozen=True, eq=False)
class PyramidLevel:
    """One level of an RGB-D pyramid: ``depth_m`` (HxW float32, NaN where invalid),
    ``intensity`` (HxW float32 grey in [0, 1]) and the level's 3x3 ``K`` (pixels)."""

    depth_m: np.ndarray
    intensity: np.ndarray
    K: np.ndarray


def rgbd_pyramid(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,  # noqa: N803
    *,
    levels: int,
    depth_max_m: float,
    depth_diff_m: float,
) -> tuple[PyramidLevel, ...]:
    """``levels`` levels of an RGB-D frame (HxWx3 uint8, HxW metres), coarsest first.

    Depth at or beyond ``depth_max_m`` is invalid (Open3D's ``ClipTransform``); a coarser depth
    averages only neighbours within ``2 * depth_diff_m`` of the centre, as Open3D's odometry does.
    """
    rgb_unit = np.ascontiguousarray(rgb, dtype=np.float32) / np.float32(255.0)
    intensity = cv2.cvtColor(rgb_unit, cv2.COLOR_RGB2GRAY)
    depth = np.asarray(depth_m, dtype=np.float32)
    depth = np.where((depth > 0) & (depth < depth_max_m), depth, np.float32(np.nan))
    pyramid = [PyramidLevel(depth, intensity, np.asarray(K, dtype=np.float64))]
    for _ in range(levels - 1):
        finer = pyramid[-1]
        K_half = finer.K / 2.0
        K_half[2, 2] = 1.0
        coarser = PyramidLevel(
            pyrdown_depth(finer.depth_m, 2 * depth_diff_m),
            pyrdown_intensity(finer.intensity),
            K_half,
        )
        pyramid.append(coarser)
    return tuple(pyramid[::-1])


def pyrdown_intensity(image: np.ndarray) -> np.ndarray:
    """Half-size image (floor): 5x5 Gaussian of sigma 1, replicated borders, every other pixel."""
    h, w = image.shape[0] // 2, image.shape[1] // 2
    blurred = cv2.GaussianBlur(image, (5, 5), 1.0, borderType=cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(blurred[: 2 * h : 2, : 2 * w : 2])


def pyrdown_depth(depth_m: np.ndarray, diff_m: float) -> np.ndarray:
    """Half-size depth (floor): at each even pixel the binomial 5x5 mean of its valid neighbours
    within ``diff_m`` of it (the window cut at the borders); NaN where the pixel is invalid."""
    h, w = depth_m.shape[0] // 2, depth_m.shape[1] // 2
    padded = np.pad(depth_m.astype(np.float32), 2, constant_values=np.nan)
    centre = padded[2 : 2 + 2 * h : 2, 2 : 2 + 2 * w : 2]
    total = np.zeros((h, w), np.float32)
    weight = np.zeros((h, w), np.float32)
    for dy, dx in np.ndindex(5, 5):
        neighbour = padded[dy : dy + 2 * h : 2, dx : dx + 2 * w : 2]
        near = np.abs(neighbour - centre) < diff_m  # False wherever either is NaN
        total += np.where(near, neighbour * _WEIGHTS_5X5[dy, dx], np.float32(0.0))
        weight += near * _WEIGHTS_5X5[dy, dx]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(weight > 0, total / weight, np.float32(np.nan))


def sobel(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3x3 Sobel ``(d/dx, d/dy)`` of an HxW float32 image, replicated borders (NaN spreads)."""
    dx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return dx, dy
