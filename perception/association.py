"""The self-supervisory signal: proposals of two frames associated through depth and poses.

For frames k, l the depth points inside a proposal of k are moved into l
(``K · T_l^-1 · T_k · x``), the min/max of their pixels is the projected box, and proposals
whose projected box overlaps one of l's are the same object. Two rules:

- ``paper``: exactly the paper's: every depth point inside the box, IoU > 0.1, and where
  several boxes match together only the highest-IoU pairs kept (greedy, one pair per box);
- ``improved``: only the box's foreground depth (the background seen inside the box would
  stretch the projected box), points hidden behind l's own depth dropped (an occluded object
  is not matched to its occluder), a box mostly hidden not projected, and mutual-best matching.

Candidate frame pairs come from co-visibility (camera centres near, view directions alike, and
depth points of one frame landing inside the other's image), so a grid scan's neighbouring
positions and headings are paired, not only consecutive frames.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mapping.camera import downscaled_depth
from mapping.frame import Intrinsics
from mapping.geometry import backproject, box_iou, inverse, project, transform_points

PAPER_MIN_IOU = 0.1


@dataclass(frozen=True, eq=False)
class DepthView:
    """A frame as association sees it: downscaled depth and the pose of the camera.

    ``depth_m`` (h,w) float32 at ``intrinsics`` (the downscaled camera); ``scale`` is full-size
    pixels per downscaled pixel; ``T_world_cam`` 4x4 float64 or None (unposed: never paired).
    """

    depth_m: np.ndarray
    intrinsics: Intrinsics
    scale: float
    T_world_cam: np.ndarray | None

    @staticmethod
    def of(depth_m: np.ndarray, intrinsics: Intrinsics, T_world_cam, width: int) -> DepthView:
        small_depth, small = downscaled_depth(depth_m, intrinsics, width)
        return DepthView(small_depth, small, intrinsics.width / small.width, T_world_cam)


@dataclass(frozen=True, eq=False)
class Pairs:
    """Associated proposals: ``a``, ``b`` (N,) proposal ids (rows of the proposal table) in
    frames ``frame_a`` < ``frame_b``, and ``iou`` (N,) of a's projected box with b."""

    a: np.ndarray
    b: np.ndarray
    frame_a: np.ndarray
    frame_b: np.ndarray
    iou: np.ndarray

    def __len__(self) -> int:
        return len(self.a)

    def subset(self, keep: np.ndarray) -> Pairs:
        """The pairs selected by ``keep`` (a bool mask or indices)."""
        return Pairs(*(getattr(self, f)[keep] for f in _PAIR_FIELDS))

    @staticmethod
    def concatenate(parts: Sequence[Pairs]) -> Pairs:
        if not parts:
            empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, np.float32)
            return Pairs(empty_i, empty_i, empty_i, empty_i, empty_f)
        return Pairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PAIR_FIELDS))


_PAIR_FIELDS = ("a", "b", "frame_a", "frame_b", "iou")


class BoxPoints:
    """The depth points inside each proposal of one frame, kept as one ragged index array.

    ``points`` (M,3) camera-frame points of the frame's valid downscaled depth, in row-major
    pixel order; for box ``i`` its points are ``points[index[starts[i]:starts[i+1]]]``.
    """

    def __init__(self, view: DepthView, boxes_xyxy_px: np.ndarray, foreground_m: float | None):
        valid = view.depth_m > 0
        self.points = backproject(view.depth_m, view.intrinsics.K)[valid]
        z = self.points[:, 2]
        # Each valid pixel's point id; a box's points are the valid pixels of its rectangle.
        ids = np.full(valid.shape, -1, np.int64)
        ids[valid] = np.arange(len(self.points))
        boxes = np.asarray(boxes_xyxy_px, dtype=np.float64).reshape(-1, 4)
        cols, rows = _pixel_ranges(boxes, view.scale, valid.shape)
        members = []
        for (c0, c1), (r0, r1) in zip(cols, rows, strict=True):
            inside = ids[r0:r1, c0:c1].ravel()
            members.append(inside[inside >= 0])
        counts = np.array([len(m) for m in members], np.int64)
        index = np.concatenate(members) if members else np.zeros(0, np.int64)
        if foreground_m is not None and len(index):
            front = _tenth_percentiles(z[index], counts)
            keep = z[index] <= np.repeat(front, counts) + foreground_m
            index = index[keep]
            counts = np.bincount(np.repeat(np.arange(len(counts)), counts)[keep],
                                 minlength=len(counts))  # fmt: skip
        self.index = index
        self.starts = np.concatenate([[0], np.cumsum(counts)])
        # (n,) mean depth of each box's points (m), NaN for a box without any.
        self.depth_m = np.array([z[self.index[a:b]].mean() if b > a else np.nan
                                 for a, b in zip(self.starts[:-1], self.starts[1:])])  # fmt: skip

    def __len__(self) -> int:
        return len(self.starts) - 1

    @cached_property
    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        """(``index`` into the points some box holds, those points (3,M') one coordinate a
        row): projecting a frame's boxes into each of its partners moves these alone."""
        used, gathered = np.unique(self.index, return_inverse=True)
        return gathered, np.ascontiguousarray(self.points[used].T)

    @cached_property
    def runs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((n,) points each box holds, (len(index),) the box of each entry of ``index``, the
        first entry of each box that holds any): the reductions over boxes' runs."""
        counts = np.diff(self.starts)
        return counts, np.repeat(np.arange(len(self)), counts), self.starts[:-1][counts > 0]

    def centres_m(self) -> np.ndarray:
        """(n, 3) camera-frame median of each box's points (m), NaN rows for a box without any.

        The median, not the mean: a loose box's few background points do not pull it."""
        out = np.full((len(self), 3), np.nan)
        for i in range(len(self)):
            members = self.index[self.starts[i] : self.starts[i + 1]]
            if len(members):
                out[i] = np.median(self.points[members], axis=0)
        return out


def _pixel_ranges(boxes: np.ndarray, scale: float, shape: tuple[int, int]):
    """Per box (n,4) in full-size pixel-edge coordinates, the [first, last) columns and rows
    of the downscaled pixels whose centres, in full-size pixels, lie inside it."""
    h, w = shape
    u_full = (np.arange(w) + 0.5) * scale - 0.5
    v_full = (np.arange(h) + 0.5) * scale - 0.5
    cols = np.searchsorted(u_full, boxes[:, 0::2] - 0.5, side="left")
    rows = np.searchsorted(v_full, boxes[:, 1::2] - 0.5, side="left")
    return cols, rows


def _tenth_percentiles(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """NumPy's ``percentile(run, 10)`` (linear) of each run of ``values`` (``counts`` long,
    in order; NaN for an empty run; at least one value in all), from each run sorted."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ordered = np.concatenate([np.sort(run) for run in np.split(values, starts[1:])])
    virtual = (counts - 1) * 0.1
    below = np.floor(virtual)
    gamma = virtual - below
    last = np.maximum(starts + counts - 1, 0)
    first = starts + below.astype(np.int64)
    a, b = ordered[np.minimum(first, last)], ordered[np.minimum(first + 1, last)]
    diff = b - a
    out = np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)
    return np.where(counts > 0, out, np.nan)


def projected_boxes(
    points: BoxPoints,
    T_k: np.ndarray,
    view_l: DepthView,
    occlusion: tuple[float, float] | None = None,
    min_visible: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each box of frame k projected into frame l: boxes (n,4) in l's full-size pixel-edge
    coordinates (clipped to the image), which of them exist (n,) bool, and the mean depth (n,)
    of their points seen from l (m).

    ``occlusion`` = (metres, share of depth): points that l's depth shows hidden behind a
    nearer surface by more than that are dropped; a box keeping less than ``min_visible`` of
    its points is not projected.
    """
    n = len(points)
    boxes = np.zeros((n, 4))
    exists = np.zeros(n, dtype=bool)
    if n == 0 or len(points.index) == 0:
        return boxes, exists, np.full(n, np.nan)
    gathered, used_xyz = points.compact
    T = inverse(view_l.T_world_cam) @ T_k
    x, y, z = T[:3, :3] @ used_xyz + T[:3, 3:]
    K = view_l.intrinsics.K
    ahead = z > 1e-6
    zs = np.where(ahead, z, 1.0)
    u = x / zs * K[0, 0] + K[0, 2]  # in l's downscaled pixels
    v = y / zs * K[1, 1] + K[1, 2]
    keep = ahead
    if occlusion is not None:
        seen, measured = depth_under(view_l, u, v, ahead)
        hidden = seen & (measured > 0) & (measured < z - occlusion[0] - occlusion[1] * z)
        keep = seen & ~hidden
    s = view_l.scale
    ok = keep[gathered]
    counts, box_of, firsts = points.runs
    holding = counts > 0
    kept = np.zeros(n)
    kept[holding] = np.add.reduceat(ok, firsts, dtype=np.int64)
    exists = (kept > 0) & (kept >= min_visible * np.maximum(counts, 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.bincount(box_of, weights=np.where(keep, z, 0.0)[gathered], minlength=n) / kept
    # Downscaled pixel centres to full-size pixel-edge coordinates; each point stands for a
    # downscaled pixel, s full-size pixels wide, so the box reaches half of one past its centre.
    # Points not kept are NaN, which fmin and fmax pass over.
    for col, centres in enumerate(((u + 0.5) * s, (v + 0.5) * s)):
        per_entry = np.where(keep, centres, np.nan)[gathered]
        for offset, reduce, fill, edge in ((0, np.fmin, np.inf, -0.5 * s),
                                           (2, np.fmax, -np.inf, 0.5 * s)):  # fmt: skip
            out = np.full(n, fill)
            out[holding] = reduce.reduceat(per_entry, firsts)
            boxes[:, col + offset] = np.where(np.isnan(out), fill, out) + edge
    W, H = view_l.intrinsics.width * s, view_l.intrinsics.height * s
    boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, W)
    boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, H)
    exists &= (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return boxes, exists, depth


def depth_under(
    view: DepthView, u: np.ndarray, v: np.ndarray, ahead: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(seen (N,): points ``ahead`` of the camera whose (u, v), in the view's downscaled
    pixels, round into its image; the view's depth (N,) at those pixels, 0 where not seen)."""
    h, w = view.depth_m.shape
    with np.errstate(invalid="ignore"):  # u, v of points not ahead may be NaN: never used
        iu, iv = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    seen = ahead & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    # Read at a clipped pixel and zeroed where not seen: cheaper than selecting the seen ones.
    flat = np.clip(iv, 0, h - 1) * w + np.clip(iu, 0, w - 1)
    return seen, np.where(seen, view.depth_m.ravel()[flat], 0)  # a Python 0 keeps the dtype


def matched(iou: np.ndarray, min_iou: float, mutual: bool) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of an IoU matrix (n_k, n_l) above ``min_iou``, each box in one pair.

    ``mutual``: i's best j where i is also j's best. Otherwise the paper's "only the pairs with
    the highest IoU are kept": greedily, highest IoU first, each box taken once.
    """
    none = np.zeros(0, np.int64)
    if iou.size == 0:
        return none, none
    if mutual:
        best_j = iou.argmax(axis=1)
        rows = np.arange(len(iou))
        ok = (iou[rows, best_j] > min_iou) & (iou.argmax(axis=0)[best_j] == rows)
        return rows[ok], best_j[ok]
    candidates = np.argwhere(iou > min_iou)
    order = np.argsort(-iou[candidates[:, 0], candidates[:, 1]], kind="stable")
    used_i, used_j, pairs = set(), set(), []
    for i, j in candidates[order]:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((i, j))
    if not pairs:
        return none, none
    i, j = np.array(pairs, np.int64).T
    return i, j


@dataclass(frozen=True)
class AssociationRule:
    """How two frames' proposals are matched (see the module docstring)."""

    name: str = "improved"
    min_iou: float = 0.3
    foreground_m: float | None = 0.3
    occlusion_m: float = 0.05
    occlusion_share: float = 0.03
    min_visible: float = 0.5
    mutual: bool = True
    symmetric: bool = True
    depth_gap_m: float | None = 0.1
    depth_gap_share: float = 0.05

    @staticmethod
    def paper() -> AssociationRule:
        return AssociationRule("paper", PAPER_MIN_IOU, None, 0.0, 0.0, 0.0, False, False, None)

    @property
    def depth_tolerance(self) -> tuple[float, float] | None:
        return None if self.depth_gap_m is None else (self.depth_gap_m, self.depth_gap_share)

    @property
    def occlusion(self) -> tuple[float, float] | None:
        return None if self.name == "paper" else (self.occlusion_m, self.occlusion_share)


def projected_iou(
    points_k: BoxPoints,
    view_k: DepthView,
    view_l: DepthView,
    boxes_l: np.ndarray,
    points_l_depth: np.ndarray,
    rule: AssociationRule,
) -> np.ndarray:
    """(n_k, n_l) IoU of frame k's proposals projected into l with l's proposals."""
    projected, exists, depth = projected_boxes(
        points_k, view_k.T_world_cam, view_l, rule.occlusion, rule.min_visible
    )
    if len(boxes_l) == 0 or len(projected) == 0:
        return np.zeros((len(projected), len(boxes_l)))
    iou = box_iou(projected, boxes_l)
    iou[~exists] = 0.0
    if rule.depth_tolerance is not None:
        # The object seen from l must lie at the depth of l's proposal, not in front or behind.
        metres, share = rule.depth_tolerance
        gap = np.abs(depth[:, None] - points_l_depth[None, :])
        iou[~(gap <= metres + share * points_l_depth[None, :])] = 0.0
    return iou


def associate_pair(
    points_k: BoxPoints,
    points_l: BoxPoints,
    view_k: DepthView,
    view_l: DepthView,
    boxes_k: np.ndarray,
    boxes_l: np.ndarray,
    rule: AssociationRule,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches (i, j, IoU) between the proposals of frames k and l.

    The paper projects k's boxes into l; the improved rule also l's into k and takes the
    smaller of the two IoUs, so a pair must agree both ways.
    """
    iou = projected_iou(points_k, view_k, view_l, boxes_l, points_l.depth_m, rule)
    if rule.symmetric:
        back = projected_iou(points_l, view_l, view_k, boxes_k, points_k.depth_m, rule)
        iou = np.minimum(iou, back.T)
    i, j = matched(iou, rule.min_iou, rule.mutual)
    return i, j, iou[i, j]


def covisible_pairs(
    views: Sequence[DepthView],
    max_distance_m: float = 3.0,
    max_angle_deg: float = 70.0,
    min_overlap: float = 0.3,
    max_partners: int = 20,
    samples: int = 400,
    seed: int = 0,
) -> np.ndarray:
    """Frame pairs (P,2) with k < l that see the same part of the scene.

    Near cameras with alike view directions are checked by moving a sample of k's depth points
    into l (and back): a pair is kept where at least ``min_overlap`` of them land in the other
    image, in front of its camera. A frame keeps at most ``max_partners`` later partners, spread
    evenly over them (a video's next frames are near copies of it).
    """
    posed = [i for i, v in enumerate(views) if v.T_world_cam is not None]
    if len(posed) < 2:
        return np.zeros((0, 2), np.int64)
    poses = np.stack([views[i].T_world_cam for i in posed])
    later_of = _near_alike_later(poses, max_distance_m, max_angle_deg)
    samples_of = sampled_points(views, samples, seed)
    pairs = []
    for a, later in enumerate(later_of):
        kept = []
        for b in later:
            k, l = posed[a], posed[b]
            overlap = min(
                _landing_share(samples_of[k], views[k], views[l]),
                _landing_share(samples_of[l], views[l], views[k]),
            )
            if overlap >= min_overlap:
                kept.append(l)
        if len(kept) > max_partners:
            kept = [
                kept[i] for i in np.linspace(0, len(kept) - 1, max_partners).round().astype(int)
            ]
        pairs.extend((posed[a], l) for l in kept)
    return np.array(pairs, np.int64).reshape(-1, 2)


def _near_alike_later(poses: np.ndarray, max_distance_m: float, max_angle_deg: float):
    """For each camera of ``poses`` (N,4,4), the later ones (ascending) whose centres lie within
    ``max_distance_m`` and whose optical axes within ``max_angle_deg``: a KD-tree's neighbours,
    so memory grows with the pairs found, not with N^2 (a long tour's thousands of frames)."""
    from scipy.spatial import cKDTree

    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    near = cKDTree(centres).query_pairs(max_distance_m, output_type="ndarray")
    a, b = np.sort(near, axis=1).T if len(near) else (np.zeros(0, np.int64),) * 2
    alike = np.einsum("ij,ij->i", axes[a], axes[b]) >= np.cos(np.radians(max_angle_deg))
    a, b = a[alike], b[alike]
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    starts = np.searchsorted(a, np.arange(len(poses) + 1))
    return [b[starts[i] : starts[i + 1]] for i in range(len(poses))]


def sampled_points(views: Sequence[DepthView], count: int, seed: int = 0) -> dict[int, np.ndarray]:
    """{frame: (<= count, 3) camera-frame points drawn from its valid depth} for each posed
    view. Each frame draws from its own generator (``seed``, frame index): a frame's sample,
    and so its overlaps, are the same whichever other frames have poses, so association from
    estimated poses (a frame lost) and from ground truth are judged on the same points."""
    return {
        i: _sample_points(v, count, np.random.default_rng([seed, i]))
        for i, v in enumerate(views)
        if v.T_world_cam is not None
    }


def _sample_points(view: DepthView, count: int, rng: np.random.Generator) -> np.ndarray:
    v, u = np.nonzero(view.depth_m > 0)
    if len(u) > count:
        pick = rng.choice(len(u), count, replace=False)
        v, u = v[pick], u[pick]
    return backproject(view.depth_m, view.intrinsics.K)[v, u]


def _landing_share(points_cam: np.ndarray, view_a: DepthView, view_b: DepthView) -> float:
    if len(points_cam) == 0:
        return 0.0
    points_world = transform_points(view_a.T_world_cam, points_cam)
    uv, z = project(view_b.intrinsics.K, view_b.T_world_cam, points_world)
    u, v = uv[:, 0], uv[:, 1]
    h, w = view_b.depth_m.shape
    inside = (z > 0.1) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    return float(inside.mean())


def associate(
    views: Sequence[DepthView],
    boxes: Sequence[np.ndarray],
    first_id: Sequence[int],
    frame_pairs: np.ndarray,
    rule: AssociationRule,
    progress: Callable[[int, int], None] | None = None,
) -> Pairs:
    """The positive pairs of every candidate frame pair.

    ``boxes[f]`` are frame f's proposals (n_f,4), ``first_id[f]`` the proposal id of its first.
    """
    cache: dict[int, BoxPoints] = {}

    def points_of(f: int) -> BoxPoints:
        if f not in cache:
            cache[f] = BoxPoints(views[f], boxes[f], rule.foreground_m)
        return cache[f]

    parts = []
    for n, (k, l) in enumerate(frame_pairs):
        i, j, iou = associate_pair(
            points_of(k), points_of(l), views[k], views[l], boxes[k], boxes[l], rule
        )
        parts.append(_pairs(first_id[k] + i, first_id[l] + j, k, l, iou))
        if progress:
            progress(n + 1, len(frame_pairs))
        for f in list(cache):  # frame pairs come in k order: keep the cache small
            if f < k:
                del cache[f]
    return _unique(Pairs.concatenate(parts))


def _pairs(a, b, k, l, iou) -> Pairs:
    n = len(a)
    return Pairs(
        np.asarray(a, np.int64),
        np.asarray(b, np.int64),
        np.full(n, k, np.int64),
        np.full(n, l, np.int64),
        np.asarray(iou, np.float32),
    )


def _unique(pairs: Pairs) -> Pairs:
    """One row per (a, b), keeping its highest IoU."""
    if len(pairs) == 0:
        return pairs
    order = np.lexsort((-pairs.iou, pairs.b, pairs.a))
    a, b = pairs.a[order], pairs.b[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = (a[1:] != a[:-1]) | (b[1:] != b[:-1])
    return pairs.subset(order[first])
