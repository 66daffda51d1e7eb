"""Geometric proposals from depth alone: remove the dominant planes, segment what remains.

Floors, walls and table tops are found by RANSAC (``plane_inliers``, in numpy) and taken away
when they are large in metric extent (an object's face is a plane too, but a small one); what
remains is cut at depth jumps and split into connected components, whose boxes are the
proposals; a second set is also cut at concave creases, where objects meet each other or their
support (an object's own convex edges are kept: a box is not split into its faces). Several
jump thresholds, the creases and a merge of touching segments give proposals at more than one
scale, overlapping the way an RPN's do. No weights, class-agnostic, and fast: it
works on a downscaled depth image.
"""

from __future__ import annotations

from typing import Literal, get_args

import cv2
import numpy as np

from mapping.camera import downscaled_depth
from mapping.frame import Frame
from mapping.geometry import backproject, min_box_size_px
from perception.proposals import Proposals, finished

CreaseKind = Literal["any", "concave"]  # what a crease cut takes: any turn, or concave ones only
# What a plane's extent is measured on: all its inliers, or their largest connected piece.
PlaneExtentOf = Literal["inliers", "largest_piece"]


class GeometricProposals:
    """Depth-segmentation proposals (the default source)."""

    name = "geometric"
    per_frame = True  # RANSAC is seeded per frame

    def __init__(
        self,
        width: int = 160,
        depth_max_m: float = 5.0,
        plane_distance_m: float = 0.02,
        plane_min_share: float = 0.04,
        plane_min_extent_m: float = 0.5,
        plane_extent_of: PlaneExtentOf = "inliers",
        max_planes: int = 6,
        ransac_iterations: int = 60,
        ransac_points: int = 4000,
        jump_ratios: tuple[float, ...] = (0.01, 0.03),
        crease_deg: float | None = 30.0,
        crease_kind: CreaseKind = "concave",
        cut_at_holes: bool = True,
        merge_px: int = 0,
        min_segment_px: int = 6,
        nms_iou: float = 0.7,
        max_count: int = 100,
        seed: int = 0,
    ) -> None:
        self.width = width
        self.depth_max_m = depth_max_m
        self.plane_distance_m = plane_distance_m
        self.plane_min_share = plane_min_share
        self.plane_min_extent_m = plane_min_extent_m
        self.plane_extent_of = _one_of("plane_extent_of", plane_extent_of, PlaneExtentOf)
        self.max_planes = max_planes
        self.ransac_iterations = ransac_iterations
        self.ransac_points = ransac_points
        self.jump_ratios = tuple(jump_ratios)
        self.crease_deg = crease_deg
        self.crease_kind = _one_of("crease_kind", crease_kind, CreaseKind)
        self.cut_at_holes = cut_at_holes
        self.merge_px = merge_px
        self.min_segment_px = min_segment_px
        self.nms_iou = nms_iou
        self.max_count = max_count
        self.seed = seed

    def propose(self, frame: Frame) -> Proposals:
        depth, small = downscaled_depth(frame.depth_m, frame.intrinsics, self.width)
        valid = (depth > 0) & (depth < self.depth_max_m)
        points = backproject(depth, small.K)
        rest = valid & ~self.structure(points, valid)
        creases = (
            normal_edges(points, valid, self.crease_deg, concave_only=self.crease_kind == "concave")
            if self.crease_deg
            else None
        )
        masks = []
        for ratio in self.jump_ratios:
            cuts = [depth_edges(depth, ratio, self.cut_at_holes)]
            if creases is not None:
                cuts.append(cuts[0] | creases)
            for cut in cuts:
                masks.append((rest & ~cut, 1.0))
                if self.merge_px > 0:
                    # Touching segments merged: groups, and objects split by a seam.
                    kernel = np.ones((2 * self.merge_px + 1,) * 2, np.uint8)
                    grown = cv2.dilate((rest & ~cut).astype(np.uint8), kernel) > 0
                    masks.append((grown & rest, 0.9))
        scale = frame.intrinsics.width / small.width
        least = min_box_size_px(frame.intrinsics.width, frame.intrinsics.height)
        boxes, scores = [], []
        for mask, weight in masks:
            b, s = segment_boxes(mask, depth, frame.depth_m, scale, self.min_segment_px, least)
            boxes.append(b)
            scores.append(weight * s)
        return finished(
            np.concatenate(boxes),
            np.concatenate(scores),
            frame.intrinsics.width,
            frame.intrinsics.height,
            self.nms_iou,
            self.max_count,
        )

    def structure(self, points: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """HxW mask of the pixels on large planes (floor, walls, table tops)."""
        h, w = valid.shape
        flat = np.flatnonzero(valid)
        mask = np.zeros(h * w, dtype=bool)
        if len(flat) < 3:
            return mask.reshape(h, w)
        rng = np.random.default_rng(self.seed)  # per frame: a frame's planes its own
        cloud = points.reshape(-1, 3)[flat]
        remaining = np.arange(len(flat))
        least = max(3, int(self.plane_min_share * len(flat)))
        for _ in range(self.max_planes):
            if len(remaining) < least:
                break
            inliers = self.plane_inliers(cloud[remaining], rng)
            if len(inliers) < least:
                break
            chosen = remaining[inliers]
            if self.plane_extent_of == "largest_piece":
                chosen_piece = chosen[largest_piece(flat[chosen], (h, w))]
            else:
                chosen_piece = chosen
            if minor_extent_m(cloud[chosen_piece]) >= self.plane_min_extent_m:
                mask[flat[chosen]] = True
            remaining = np.delete(remaining, inliers)
        return mask.reshape(h, w)

    def plane_inliers(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ids into ``points`` (N,3) of the best RANSAC plane's inliers.

        Each of ``ransac_iterations`` planes through three drawn points is scored on at most
        ``ransac_points`` of them, evenly spread: its inliers' count, then their RMS distance,
        as Open3D's ``segment_plane`` ranks them. The count in a few thousand points ranks
        planes as all of them do, and the planes are scored at once (one product), where
        Open3D scores every point one plane at a time; the winner's inliers are then taken
        from all the points, in its own band (Open3D returns the winner's least-squares
        refit, whose band, tried, took up to 13 % more points into a plane and left 10-15 %
        fewer proposals on tuning worlds 13 and 14).
        """
        sample = points[:: -(-len(points) // self.ransac_points)]
        a, b, c = sample[rng.integers(0, len(sample), (3, self.ransac_iterations))]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        drawn = norms > 1e-12  # three distinct points not on a line
        if not drawn.any():
            return np.zeros(0, np.int64)
        normals = normals[drawn] / norms[drawn, None]
        offsets = -np.einsum("ij,ij->i", normals, a[drawn])
        # einsum's own loops, not BLAS: BLAS's threads would crowd the proposal workers' cores.
        distance = np.abs(np.einsum("ij,kj->ik", sample, normals) + offsets)
        inside = distance < self.plane_distance_m
        counts = inside.sum(axis=0)
        rms = np.sqrt((np.where(inside, distance, 0.0) ** 2).sum(axis=0) / np.maximum(counts, 1))
        best = np.lexsort((rms, -counts))[0]
        distance = np.abs(np.einsum("ij,j->i", points, normals[best]) + offsets[best])
        return np.flatnonzero(distance < self.plane_distance_m)


def _one_of(name: str, value: str, kind) -> str:
    """``value`` where it is one of the ``Literal`` ``kind``'s; a ValueError naming ``name``."""
    if value not in get_args(kind):
        raise ValueError(f"{name} must be one of {get_args(kind)}, not {value!r}")
    return value


def largest_piece(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Ids into ``pixels`` (flat indices of an HxW image) of their largest 8-connected piece.

    A plane is large when one piece of it is: a plane through the scene picks up, within its
    band, slices of many objects (a bottle's shoulder, a box's foot, a can's front) whose
    spread alone passes for a wall's."""
    image = np.zeros(shape[0] * shape[1], np.uint8)
    image[pixels] = 1
    count, labels = cv2.connectedComponents(image.reshape(shape), connectivity=8)
    of_pixel = labels.ravel()[pixels]
    if count <= 2:
        return np.arange(len(pixels))
    return np.flatnonzero(of_pixel == np.argmax(np.bincount(of_pixel)))


def minor_extent_m(points: np.ndarray) -> float:
    """The smaller in-plane extent (m) of planar points (a uniform spread of width w has
    standard deviation w / sqrt(12))."""
    sample = points[:: max(1, len(points) // 2000)]
    spread = np.linalg.svd(sample - sample.mean(axis=0), compute_uv=False) / np.sqrt(len(sample))
    return float(np.sqrt(12.0) * spread[1]) if len(spread) > 1 else 0.0


def depth_edges(depth_m: np.ndarray, ratio: float, cut_at_holes: bool = True) -> np.ndarray:
    """HxW mask of the far side of depth jumps above ``ratio`` of the depth: the background
    pixel is cut, so the object in front keeps its whole silhouette.

    With ``cut_at_holes`` a hole (no depth, 0) counts as a nearer surface, so every pixel beside
    one is cut: an object loses a ring wherever its depth runs out (a box's side face at a
    grazing angle, an occlusion shadow, a speckle), and a box near the size filter falls under
    it. Kept as the default because it measured better downstream (README, geometric)."""
    jump_x, jump_y = np.diff(depth_m, axis=1), np.diff(depth_m, axis=0)
    if not cut_at_holes:
        known = depth_m > 0
        jump_x = np.where(known[:, 1:] & known[:, :-1], jump_x, 0.0)
        jump_y = np.where(known[1:] & known[:-1], jump_y, 0.0)
    return far_sides(depth_m, jump_x, jump_y, ratio)


def far_sides(depth_m: np.ndarray, jump_x: np.ndarray, jump_y: np.ndarray, ratio: float):
    """Mark, for every 4-neighbour jump beyond ``ratio`` of the nearer depth, its farther pixel."""
    edges = np.zeros(depth_m.shape, dtype=bool)
    near_x = np.minimum(depth_m[:, 1:], depth_m[:, :-1])
    near_y = np.minimum(depth_m[1:], depth_m[:-1])
    big_x = np.abs(jump_x) > ratio * near_x
    big_y = np.abs(jump_y) > ratio * near_y
    edges[:, 1:] |= big_x & (jump_x > 0)
    edges[:, :-1] |= big_x & (jump_x < 0)
    edges[1:] |= big_y & (jump_y > 0)
    edges[:-1] |= big_y & (jump_y < 0)
    return edges


def normal_edges(
    points: np.ndarray, valid: np.ndarray, angle_deg: float, concave_only: bool = False
) -> np.ndarray:
    """HxW mask of creases: pixels whose surface normal turns by more than ``angle_deg`` from a
    4-neighbour's (an object's face standing on a table top, two faces of a box).

    ``concave_only`` keeps the inward folds (the crease farther from the camera than both
    sides: a valley as seen from it), LCCP's convexity criterion (Stein et al., CVPR 2014):
    objects are mostly convex, so where two touch each other or their support the surface
    folds inwards, while an object's own edges (a box's faces, a bottle's shoulder) fold
    outwards and stay whole.
    """
    step = 2  # a wider baseline than one pixel keeps depth noise out of the normals
    du = np.zeros_like(points)
    dv = np.zeros_like(points)
    du[:, step:-step] = points[:, 2 * step :] - points[:, : -2 * step]
    dv[step:-step] = points[2 * step :] - points[: -2 * step]
    normals = np.cross(du, dv)
    length = np.linalg.norm(normals, axis=2)
    ok = valid & (length > 0)
    ok[:, :step] = ok[:, -step:] = False
    ok[:step] = ok[-step:] = False
    normals /= np.where(length > 0, length, 1.0)[..., None]
    cos_limit = np.cos(np.radians(angle_deg))
    depth = points[..., 2]
    turn_x = ok[:, 1:] & ok[:, :-1]
    turn_x &= np.einsum("hwc,hwc->hw", normals[:, 1:], normals[:, :-1]) < cos_limit
    turn_y = ok[1:] & ok[:-1]
    turn_y &= np.einsum("hwc,hwc->hw", normals[1:], normals[:-1]) < cos_limit
    if concave_only:
        # Normals made to face the camera; then (n_a - n_b) . (p_a - p_b) < 0 is a fold inwards.
        normals *= np.where(np.einsum("hwc,hwc->hw", normals, points) > 0, -1.0, 1.0)[..., None]
        turn_x &= _folds_in(normals[:, 1:], normals[:, :-1], points[:, 1:], points[:, :-1])
        turn_y &= _folds_in(normals[1:], normals[:-1], points[1:], points[:-1])
    # A crease is cut on its far side too, as a depth jump is: a 1 here marks "turned".
    jump_x = np.where(turn_x, np.sign(np.diff(depth, axis=1)) * 1e9, 0.0)
    jump_y = np.where(turn_y, np.sign(np.diff(depth, axis=0)) * 1e9, 0.0)
    return far_sides(depth, jump_x, jump_y, 0.0)


def _folds_in(n_a: np.ndarray, n_b: np.ndarray, p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Whether the surface folds inwards (a valley as seen from the camera) between neighbours
    a and b: camera-facing normals ``n`` and points ``p``, both HxWx3."""
    return np.einsum("hwc,hwc->hw", n_a - n_b, p_a - p_b) < 0


def segment_boxes(
    mask: np.ndarray,
    depth_m: np.ndarray,
    full_depth_m: np.ndarray,
    scale: float,
    min_px: int,
    least_wh_px: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution boxes (N,4, pixel edges) and scores of the connected components of the
    downscaled ``mask``.

    Each box is refined at full resolution (the downscaled grid alone misplaces an edge by up
    to ``scale`` pixels, enough to lose a thin object to the size filter): the full-resolution
    pixels near the segment whose depth lies in the segment's depth range. The score is the
    share of its box a segment fills: compact blobs (objects) over thin, sprawling ones.
    Segments whose window is narrower or shorter than ``least_wh_px`` (the size filter's
    least box) are skipped: a refined box never leaves its window.
    """
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=4
    )
    boxes, scores = [], []
    h_small, w_small = mask.shape
    h_full, w_full = full_depth_m.shape
    kernel = np.ones((3, 3), np.uint8)
    for label in np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_px):
        if label == 0:
            continue
        x, y, w, h, area = stats[label]
        # A window one downscaled pixel wider than the segment on each side.
        xs0, ys0 = max(0, x - 1), max(0, y - 1)
        xs1, ys1 = min(w_small, x + w + 1), min(h_small, y + h + 1)
        x0, y0 = int(round(xs0 * scale)), int(round(ys0 * scale))
        x1, y1 = min(w_full, int(round(xs1 * scale))), min(h_full, int(round(ys1 * scale)))
        if x1 - x0 < least_wh_px[0] or y1 - y0 < least_wh_px[1]:
            continue
        segment = labels[ys0:ys1, xs0:xs1] == label
        near, far = np.percentile(depth_m[ys0:ys1, xs0:xs1][segment], (2, 98))
        support = cv2.resize(
            cv2.dilate(segment.astype(np.uint8), kernel),
            (x1 - x0, y1 - y0),
            interpolation=cv2.INTER_NEAREST,
        )
        window = full_depth_m[y0:y1, x0:x1]
        margin = 0.02 + 0.02 * far
        hits = (support > 0) & (window > near - margin) & (window < far + margin)
        rows, cols = np.flatnonzero(hits.any(axis=1)), np.flatnonzero(hits.any(axis=0))
        if len(rows) == 0:
            continue
        boxes.append((x0 + cols[0], y0 + rows[0], x0 + cols[-1] + 1, y0 + rows[-1] + 1))
        scores.append(area / max(w * h, 1))
    return np.array(boxes, np.float32).reshape(-1, 4), np.array(scores, np.float32)
