"""Label-free cues of which proposals are objects a robot could pick up, from depth alone.

Depth segments of a house are mostly parts of furniture (a shelf's compartment, a table's
leg), and same-frame triplets among them teach the embedding "which piece of wood" rather
than "which object". Two cues, measured on each box and its surroundings, tell the things on
the furniture from the furniture:

- ``extent_m``: the box's larger side in metres at its foreground's median depth: household
  objects are small;
- ``standout``: the share of the pixels beside and above the box (a band 15% of its size wide)
  that lie behind its foreground (by 5% of the depth plus 5 cm): an object stands in front of
  what is around it; a piece of a larger surface continues into its surroundings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FOREGROUND_M = 0.3  # box pixels within this of its nearest depth are its foreground
BAND = 0.15  # the band around the box, as a share of the box's larger side
BEHIND_SHARE, BEHIND_M = 0.05, 0.05


@dataclass(frozen=True, eq=False)
class ObjectCues:
    """Per box (N,): ``extent_m`` (m; NaN without depth) and ``standout`` (share in [0, 1])."""

    extent_m: np.ndarray
    standout: np.ndarray

    def object_like(self, max_extent_m: float, min_standout: float) -> np.ndarray:
        """(N,) bool: small enough and standing out enough (a box without depth is not)."""
        small = np.nan_to_num(self.extent_m, nan=np.inf) <= max_extent_m
        return small & (self.standout >= min_standout)


def object_cues(depth_m: np.ndarray, fx_px: float, boxes_xyxy_px: np.ndarray) -> ObjectCues:
    """The cues of a frame's boxes (N,4, pixel edges, in the depth image's pixels)."""
    h, w = depth_m.shape
    extent = np.full(len(boxes_xyxy_px), np.nan)
    standout = np.zeros(len(boxes_xyxy_px))
    for n, box in enumerate(np.asarray(boxes_xyxy_px, np.float64)):
        x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
        x1, y1 = min(w, int(np.ceil(box[2]))), min(h, int(np.ceil(box[3])))
        inside = depth_m[y0:y1, x0:x1]
        inside = inside[inside > 0]
        if len(inside) < 5:
            continue
        front = np.percentile(inside, 5)
        depth = float(np.median(inside[inside < front + FOREGROUND_M]))
        extent[n] = depth * max(x1 - x0, y1 - y0) / fx_px
        band = max(3, int(BAND * max(x1 - x0, y1 - y0)))
        around = np.concatenate(
            [
                depth_m[y0:y1, max(0, x0 - band) : x0].ravel(),  # left
                depth_m[y0:y1, x1 : min(w, x1 + band)].ravel(),  # right
                depth_m[max(0, y0 - band) : y0, x0:x1].ravel(),  # above (below: its support)
            ]
        )
        around = around[around > 0]
        if len(around):
            standout[n] = np.mean(around > depth * (1 + BEHIND_SHARE) + BEHIND_M)
    return ObjectCues(extent, standout)
