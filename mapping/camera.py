"""Camera models as datasets store them, and the rectifier that makes every image a pinhole one.

Readers undistort (and optionally downscale) on read, so every later stage projects with K alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapping.frame import Intrinsics

# COLMAP's parameter layouts after fx fy cx cy (or f cx cy), mapped to OpenCV's coefficient order.
_COLMAP_PARAM_COUNT = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
    "OPENCV_FISHEYE": 8,
}
MODELS = tuple(_COLMAP_PARAM_COUNT)
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CameraModel:
    """A camera as stored: pinhole ``intrinsics`` plus lens distortion.

    ``model`` is a COLMAP model name; ``distortion`` holds OpenCV's coefficients for it
    (``k1 k2 p1 p2 [k3 k4 k5 k6]`` for the OpenCV family, ``k1 k2 k3 k4`` for OPENCV_FISHEYE).
    Principal points use OpenCV's convention (the top-left pixel's centre is ``(0, 0)``).
    """

    intrinsics: Intrinsics
    model: str = "PINHOLE"
    distortion: tuple[float, ...] = ()

    @property
    def is_fisheye(self) -> bool:
        return self.model == "OPENCV_FISHEYE"

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0.0 for c in self.distortion)

    @classmethod
    def from_colmap(cls, model: str, width: int, height: int, params: list[float]) -> CameraModel:
        """A camera from a COLMAP ``cameras.txt`` line's fields.

        COLMAP puts the top-left pixel's centre at ``(0.5, 0.5)``; OpenCV at ``(0, 0)``: the
        principal point moves by half a pixel. Raises ValueError for unknown models or counts.
        """
        if model not in _COLMAP_PARAM_COUNT:
            raise ValueError(f"unknown camera model {model!r} (known: {', '.join(MODELS)})")
        if len(params) != _COLMAP_PARAM_COUNT[model]:
            raise ValueError(
                f"camera model {model} takes {_COLMAP_PARAM_COUNT[model]} parameters, "
                f"got {len(params)}"
            )
        if model.startswith("SIMPLE") or model == "RADIAL":
            f, cx, cy, *k = params
            fx = fy = f
            distortion = tuple(k) + (0.0,) * (4 - len(k)) if k else ()
        else:
            fx, fy, cx, cy, *distortion = params
            distortion = tuple(distortion)
        intrinsics = Intrinsics(int(width), int(height), fx, fy, cx - 0.5, cy - 0.5)
        return cls(intrinsics, model, tuple(float(c) for c in distortion))

    def colmap_params(self) -> list[float]:
        """The parameters as a COLMAP ``cameras.txt`` line lists them (inverse of from_colmap)."""
        k = self.intrinsics
        cx, cy = k.cx + 0.5, k.cy + 0.5
        if self.model == "SIMPLE_PINHOLE":
            return [k.fx, cx, cy]
        if self.model == "SIMPLE_RADIAL":
            return [k.fx, cx, cy, self.distortion[0]]
        if self.model == "RADIAL":
            return [k.fx, cx, cy, *self.distortion[:2]]
        return [k.fx, k.fy, cx, cy, *self.distortion]

    def resized(self, width: int, height: int) -> CameraModel:
        """The same lens for a resized image (distortion acts on normalised coordinates)."""
        return CameraModel(self.intrinsics.resized(width, height), self.model, self.distortion)

    def normalized_from_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (Nx2, ``x/z, y/z``) of raw pixel positions (Nx2)."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            k = self.intrinsics
            return (pts.reshape(-1, 2) - [k.cx, k.cy]) / [k.fx, k.fy]
        undistort = cv2.fisheye.undistortPoints if self.is_fisheye else cv2.undistortPoints
        # OpenCV's default stops after 5 iterations, about a pixel off near the corners under
        # AVD's distortion; iterate to convergence instead.
        out = undistort(
            pts, self.intrinsics.K, np.array(self.distortion), None, None, None, _UNDISTORT_CRITERIA
        )
        return out.reshape(-1, 2)


class Rectifier:
    """Turns raw images of a camera into pinhole images of ``intrinsics``.

    Downscaling comes first (to ``width`` pixels wide, aspect kept), then undistortion at the
    small size, so full-resolution remaps are never paid for. RGB is resampled bilinearly; depth
    by nearest neighbour, so no depth is invented across an edge or a hole.
    """

    def __init__(self, camera: CameraModel, width: int | None = None, undistort: bool = True):
        raw = camera.intrinsics
        out_w = int(width) if width else raw.width
        out_h = round(raw.height * out_w / raw.width)
        self.raw_size = (raw.width, raw.height)
        self.scaled = camera.resized(out_w, out_h) if (out_w, out_h) != self.raw_size else camera
        self.intrinsics = self.scaled.intrinsics
        self._maps = None
        if undistort and camera.has_distortion:
            K, D = self.intrinsics.K, np.array(camera.distortion)
            init = (
                cv2.fisheye.initUndistortRectifyMap
                if camera.is_fisheye
                else cv2.initUndistortRectifyMap
            )
            map_x, map_y = init(K, D, np.eye(3), K, (out_w, out_h), cv2.CV_32FC1)
            self._maps = (map_x, map_y)
        self._depth_rows = _centre_samples(raw.height, out_h)
        self._depth_cols = _centre_samples(raw.width, out_w)

    @property
    def resizes(self) -> bool:
        return (self.intrinsics.width, self.intrinsics.height) != self.raw_size

    def rgb(self, image: np.ndarray) -> np.ndarray:
        """The rectified uint8 HxWx3 image of a raw one."""
        if self.resizes:
            size = (self.intrinsics.width, self.intrinsics.height)
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        if self._maps is not None:
            image = cv2.remap(image, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return image

    def depth(self, depth_m: np.ndarray) -> np.ndarray:
        """The rectified float32 depth (metres, 0 = invalid) of a raw one."""
        if self.resizes:
            depth_m = depth_m[self._depth_rows][:, self._depth_cols]
        if self._maps is not None:
            depth_m = cv2.remap(
                depth_m, *self._maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
            )
        return np.ascontiguousarray(depth_m, dtype=np.float32)

    def box(self, box_xyxy_raw: tuple[float, float, float, float]):
        """The box in rectified pixel-edge coordinates, clipped to the image; None if it is gone."""
        sx = self.intrinsics.width / self.raw_size[0]
        sy = self.intrinsics.height / self.raw_size[1]
        x0, y0, x1, y1 = (
            box_xyxy_raw[0] * sx,
            box_xyxy_raw[1] * sy,
            box_xyxy_raw[2] * sx,
            box_xyxy_raw[3] * sy,
        )
        if self._maps is not None:
            x0, y0, x1, y1 = self._undistorted_box(x0, y0, x1, y1)
        w, h = self.intrinsics.width, self.intrinsics.height
        x0, x1 = float(np.clip(x0, 0, w)), float(np.clip(x1, 0, w))
        y0, y1 = float(np.clip(y0, 0, h)), float(np.clip(y1, 0, h))
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            return None
        return (x0, y0, x1, y1)

    def _undistorted_box(self, x0: float, y0: float, x1: float, y1: float):
        # The border of a box bends under distortion: follow it, then take the extremes.
        border = box_border((x0, y0, x1, y1), 17)
        xy = self.scaled.normalized_from_pixels(border - 0.5)  # edges -> pixel-centre coords
        k = self.intrinsics
        uv = xy * [k.fx, k.fy] + [k.cx, k.cy] + 0.5
        return uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()


def _centre_samples(n_in: int, n_out: int) -> np.ndarray:
    """Index of the raw pixel under each output pixel's centre."""
    centres = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    return np.clip(np.round(centres), 0, n_in - 1).astype(np.intp)


def box_border(box_xyxy, n: int) -> np.ndarray:
    """``4n`` points (x, y) along the border of a box, ``n`` per side, corners included."""
    x0, y0, x1, y1 = box_xyxy
    s = np.linspace(0.0, 1.0, n)
    xs, ys = x0 + (x1 - x0) * s, y0 + (y1 - y0) * s
    return np.concatenate(
        [
            np.stack([xs, np.full_like(xs, y0)], 1),
            np.stack([xs, np.full_like(xs, y1)], 1),
            np.stack([np.full_like(ys, x0), ys], 1),
            np.stack([np.full_like(ys, x1), ys], 1),
        ]
    )


def downscaled_depth(depth_m: np.ndarray, intrinsics: Intrinsics, width: int):
    """(depth_m, intrinsics) at ``width`` pixels (never upscaled), each new pixel taking the
    sample under its centre, so no depth is made up at edges."""
    if intrinsics.width <= width:
        return depth_m, intrinsics
    height = int(round(intrinsics.height * width / intrinsics.width))
    rows = _centre_samples(intrinsics.height, height)
    cols = _centre_samples(intrinsics.width, width)
    return np.ascontiguousarray(depth_m[rows][:, cols]), intrinsics.resized(width, height)


def downscaled_rgbd(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics, width: int):
    """(rgb, depth_m, intrinsics) at ``width`` pixels (never upscaled): rgb by area averaging,
    depth as ``downscaled_depth``."""
    depth_small, small = downscaled_depth(depth_m, intrinsics, width)
    if small is intrinsics:
        return rgb, depth_m, intrinsics
    rgb_small = cv2.resize(rgb, (small.width, small.height), interpolation=cv2.INTER_AREA)
    return rgb_small, depth_small, small
