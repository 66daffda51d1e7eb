"""The frame contract: the immutable records every stage passes along.

Conventions used throughout ssod:

- camera axes are OpenCV's: x right, y down, z forward;
- ``T_a_b`` is a 4x4 float64 rigid transform mapping coordinates in frame ``b`` to frame ``a``
  (so ``T_world_cam`` maps camera coordinates to world coordinates);
- pixel centres sit at integer coordinates (pixel ``(u, v)`` covers ``[u-0.5, u+0.5)``), so
  ``K @ x`` of a point gives the pixel it falls on;
- boxes are ``(x0, y0, x1, y1)`` in *pixel-edge* coordinates: a box covering pixel columns
  ``a..b`` inclusive is ``x0 = a, x1 = b + 1``. Scaling an image by ``s`` scales a box by ``s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: image size in pixels and the focal lengths / principal point in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - K is the field's name in every textbook
        """The 3x3 float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def resized(self, width: int, height: int) -> Intrinsics:
        """The same camera for an image resized to ``width`` x ``height`` pixels."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres are at integers, so the principal point moves by half a pixel each way.
        return Intrinsics(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )


@dataclass(frozen=True)
class Instance:
    """One annotated object instance of a dataset."""

    instance_id: int
    name: str
    category: str


@dataclass(frozen=True)
class BoxAnnotation:
    """A ground-truth box of one instance in one frame.

    ``box_xyxy_px`` is in pixel-edge coordinates of the frame as read (after undistortion and
    resizing). ``ignored`` marks boxes under the size filter: evaluation counts them neither as
    misses nor as false positives. ``difficulty`` follows AVD (1 easiest .. 5 hardest);
    ``visibility`` is the visible share of the instance's unoccluded footprint, when known.
    """

    box_xyxy_px: tuple[float, float, float, float]
    instance_id: int
    category: str
    difficulty: int
    visibility: float | None = None
    ignored: bool = False

    @property
    def width_px(self) -> float:
        return self.box_xyxy_px[2] - self.box_xyxy_px[0]

    @property
    def height_px(self) -> float:
        return self.box_xyxy_px[3] - self.box_xyxy_px[1]


@dataclass(frozen=True)
class Neighbor:
    """An edge of the view graph: ``index`` is reached from a frame by ``move``.

    Moves are ``next``/``previous`` for a video and AVD's pointers (``forward``, ``backward``,
    ``left``, ``right``, ``rotate_cw``, ``rotate_ccw``) for a grid scan.
    """

    index: int
    move: str


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame.

    ``rgb`` is uint8 HxWx3 (RGB order), ``depth_m`` float32 HxW in metres with 0 = invalid,
    registered to ``rgb`` and undistorted to the pinhole ``intrinsics``. ``T_world_cam`` is the
    4x4 float64 camera-to-world pose, or None where the sequence has none for this frame. The
    arrays are read-only.
    """

    index: int
    timestamp: float
    name: str
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    T_world_cam: np.ndarray | None = None
    boxes: tuple[BoxAnnotation, ...] = ()

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise ValueError(f"rgb must be uint8 {h}x{w}x3, got {self.rgb.dtype} {self.rgb.shape}")
        if self.depth_m.dtype != np.float32 or self.depth_m.shape != (h, w):
            raise ValueError(
                f"depth_m must be float32 {h}x{w}, got {self.depth_m.dtype} {self.depth_m.shape}"
            )
        object.__setattr__(self, "rgb", _frozen(self.rgb))
        object.__setattr__(self, "depth_m", _frozen(self.depth_m))
        if self.T_world_cam is not None:
            pose = np.asarray(self.T_world_cam, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"T_world_cam must be 4x4, got {pose.shape}")
            object.__setattr__(self, "T_world_cam", _frozen(pose))
