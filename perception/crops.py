"""Crops of proposals, cut once from the frames and kept in memory for training and embedding.

A crop is the proposal's box widened by ``context`` on each side, resized to
``size + 2 * jitter`` pixels square: training takes a random ``size`` window of it (a shifted,
slightly rescaled view), embedding the centre one. RGB is kept as uint8; the optional depth
channel as float16 metres relative to the crop's median depth.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from mapping.frame import Frame

MEAN, STD = 0.45, 0.25  # crops are normalised to about zero mean and unit spread
DEPTH_RANGE_M = 0.5  # relative depth is divided by this


@dataclass(frozen=True, eq=False)
class CropBank:
    """``rgb`` (N, S+2j, S+2j, 3) uint8 and, with depth, ``depth`` (N, S+2j, S+2j) float16, one
    row per proposal id; ``size`` S, ``jitter`` j; ``colour_jitter`` c: training crops' contrast
    gain within 1 ± c and brightness within ± 0.4 c (0: colours kept as seen)."""

    rgb: np.ndarray
    depth: np.ndarray | None
    size: int
    jitter: int
    colour_jitter: float = 0.0

    @property
    def channels(self) -> int:
        return 3 if self.depth is None else 4

    def batch(self, ids: np.ndarray, rng: np.random.Generator | None = None) -> torch.Tensor:
        """(n, C, S, S) float32 crops of ``ids``: centred, or augmented when ``rng`` is given
        (random shift within the jitter, horizontal flip, and brightness and contrast where
        ``colour_jitter`` is on)."""
        s, j = self.size, self.jitter
        n = len(ids)
        if rng is None:
            dx = dy = np.full(n, j)
        else:
            dx, dy = rng.integers(0, 2 * j + 1, n), rng.integers(0, 2 * j + 1, n)
        # One slice per crop: a fancy-indexed gather of every pixel is ~10x slower.
        windows = [(int(i), slice(y, y + s), slice(x, x + s)) for i, y, x in zip(ids, dy, dx)]
        picked = np.stack([self.rgb[w] for w in windows]) if n else self.rgb[:0, :s, :s]
        rgb = torch.from_numpy(picked).permute(0, 3, 1, 2).float() / 255.0
        parts = [rgb]
        if self.depth is not None:
            depth = np.stack([self.depth[w] for w in windows]) if n else self.depth[:0, :s, :s]
            parts.append(torch.from_numpy(depth.astype(np.float32))[:, None] / DEPTH_RANGE_M)
        if rng is not None:
            c = self.colour_jitter
            if c > 0:
                gain = torch.from_numpy(rng.uniform(1 - c, 1 + c, (n, 1, 1, 1))).float()
                bias = torch.from_numpy(rng.uniform(-0.4 * c, 0.4 * c, (n, 1, 1, 1))).float()
                mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
                parts[0] = ((rgb - mean) * gain + mean + bias).clamp(0, 1)
            flip = torch.from_numpy(rng.random(n) < 0.5)
            for p in parts:
                p[flip] = p[flip].flip(3)
        parts[0] = (parts[0] - MEAN) / STD
        return torch.cat(parts, dim=1).contiguous()


def crop_bank(
    frames: Iterable[tuple[Frame, np.ndarray]],
    count: int,
    size: int = 64,
    jitter: int = 4,
    context: float = 0.1,
    use_depth: bool = False,
    colour_jitter: float = 0.0,
) -> CropBank:
    """The crops of ``count`` proposals: ``frames`` yields each frame with the ids (n,) and
    boxes (n,4) of its proposals, as ``(frame, ids, boxes)``."""
    side = size + 2 * jitter
    rgb = np.zeros((count, side, side, 3), np.uint8)
    depth = np.zeros((count, side, side), np.float16) if use_depth else None
    for frame, ids, boxes in frames:
        for i, box in zip(ids, boxes):
            rgb[i] = _crop(frame.rgb, box, side, context, cv2.INTER_AREA)
            if depth is not None:
                d = _crop(frame.depth_m, box, side, context, cv2.INTER_NEAREST)
                valid = d > 0
                centre = np.median(d[valid]) if valid.any() else 0.0
                depth[i] = np.where(valid, np.clip(d - centre, -1.0, 1.0), 0.0)
    return CropBank(rgb, depth, size, jitter, colour_jitter)


def _crop(image: np.ndarray, box: np.ndarray, side: int, context: float, interpolation: int):
    x0, y0, x1, y1 = (float(c) for c in box)
    mx, my = context * (x1 - x0), context * (y1 - y0)
    h, w = image.shape[:2]
    left, top = int(np.floor(x0 - mx)), int(np.floor(y0 - my))
    right, bottom = max(left + 1, int(np.ceil(x1 + mx))), max(top + 1, int(np.ceil(y1 + my)))
    inner = image[max(0, top) : min(h, bottom), max(0, left) : min(w, right)]
    # Beyond the image the crop repeats its border, as an augmenting shift would.
    padded = cv2.copyMakeBorder(
        np.ascontiguousarray(inner),
        max(0, -top),
        max(0, bottom - h),
        max(0, -left),
        max(0, right - w),
        cv2.BORDER_REPLICATE,
    )
    return cv2.resize(padded, (side, side), interpolation=interpolation)
