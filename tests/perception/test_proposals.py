import cv2
import numpy as np
import pytest

from mapping.camera import downscaled_depth
from mapping.frame import BoxAnnotation
from mapping.geometry import backproject
from perception import geometric
from perception.geometric import GeometricProposals, depth_edges, normal_edges, segment_boxes
from perception.proposals import GtProposals, finished, large_enough, nms_keep
from tests.perception.scene import pose, render


def test_size_filter_scales_with_resolution():
    # 100x75 at 1920x1080 is 33.3x33.3 at 640x480.
    boxes = np.array([[0, 0, 34, 34], [0, 0, 33, 34], [0, 0, 34, 33]], np.float32)
    assert large_enough(boxes, 640, 480).tolist() == [True, False, False]
    assert large_enough(boxes * 3, 1920, 1440).tolist() == [True, False, False]


def test_finished_clips_filters_suppresses_and_caps():
    boxes = np.array(
        [[-10, 0, 60, 60], [0, 0, 58, 60], [100, 100, 110, 110], [200, 200, 260, 260]], np.float32
    )
    scores = np.array([0.9, 0.8, 0.99, 0.5], np.float32)
    out = finished(boxes, scores, 640, 480, nms_iou=0.7, max_count=10)
    np.testing.assert_allclose(out.boxes_xyxy_px, [[0, 0, 60, 60], [200, 200, 260, 260]])
    assert out.scores.tolist() == [np.float32(0.9), np.float32(0.5)]
    assert len(finished(boxes, scores, 640, 480, 0.7, max_count=1)) == 1


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30]], np.float32)
    assert nms_keep(boxes, np.array([0.5, 0.9, 0.1]), 0.5).tolist() == [1, 2]


def test_gt_proposals_are_the_boxes_over_the_size_filter():
    frame, _ = render(pose(0.0, 0.0, 0.0))
    small = BoxAnnotation((0, 0, 5, 5), 9, "can", 1, ignored=True)
    frame = type(frame)(**{**frame.__dict__, "boxes": frame.boxes + (small,)})
    out = GtProposals().propose(frame)
    assert len(out) == 3
    assert set(map(tuple, out.boxes_xyxy_px.tolist())) == {b.box_xyxy_px for b in frame.boxes[:3]}


@pytest.mark.parametrize("kind", ["any", "concave"])
def test_geometric_proposals_find_every_object_of_a_rendered_scene(kind):
    for T in (pose(0.0, 0.0, 0.0), pose(0.5, 0.6, -20.0), pose(0.2, -0.5, 15.0)):
        frame, _ = render(T)
        out = GeometricProposals(width=160, crease_kind=kind).propose(frame)
        assert 0 < len(out) <= 100
        from mapping.geometry import box_iou

        gt = np.array([b.box_xyxy_px for b in frame.boxes])
        assert (box_iou(gt, out.boxes_xyxy_px).max(axis=1) >= 0.5).all()


def test_geometric_proposals_of_a_frame_without_depth_are_empty():
    frame, _ = render(pose(0.0, 0.0, 0.0))
    blank = type(frame)(**{**frame.__dict__, "depth_m": np.zeros_like(frame.depth_m)})
    assert len(GeometricProposals().propose(blank)) == 0


def test_depth_edges_mark_only_the_far_side():
    depth = np.full((4, 6), 1.0, np.float32)
    depth[:, 3:] = 2.0
    edges = depth_edges(depth, 0.05)
    assert edges[:, 3].all() and not edges[:, 2].any()


def test_depth_edges_cut_beside_a_hole_only_when_asked():
    depth = np.full((5, 8), 1.0, np.float32)
    depth[:, 6:] = 0.0  # no depth: a grazing side face, a shadow
    depth[2, 2] = 0.0  # a speckle
    assert not depth_edges(depth, 0.05, cut_at_holes=False).any()
    cut = depth_edges(depth, 0.05)
    assert cut[:, 5].all() and cut[1, 2] and cut[2, 1] and cut[2, 3] and cut[3, 2]
    assert cut.sum() == 5 + 4


def _wedge(apex_nearer: bool, fold_along: str = "y") -> np.ndarray:
    """40x60 camera-frame points (m) of two planes meeting at 90 degrees along the line x = 0
    (a vertical fold) or y = 0 (a horizontal one, the grid transposed), 2 m away: their fold
    nearer the camera than their sides (a box's edge) or farther (a room's corner, an object
    standing against another)."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 60), np.linspace(-0.3, 0.3, 40))
    z = 2.0 + np.abs(x) if apex_nearer else 2.0 - np.abs(x)
    points = np.stack([x, y, z], axis=2)
    return points if fold_along == "y" else points.transpose(1, 0, 2)[..., [1, 0, 2]]


@pytest.mark.parametrize("fold_along", ["y", "x"])
def test_creases_of_any_kind_cut_both_folds_concave_ones_only_the_inward_fold(fold_along):
    for apex_nearer in (True, False):
        points = _wedge(apex_nearer, fold_along)
        valid = np.ones(points.shape[:2], bool)
        # Normals span 4 px (noise), so the fold's 90 degrees turn by ~28 between neighbours.
        every = normal_edges(points, valid, 20.0)
        inward = normal_edges(points, valid, 20.0, concave_only=True)
        if fold_along == "x":  # back to the fold between columns 29 and 30
            every, inward = every.T, inward.T
        # Away from the fold the planes are flat.
        assert every[2:-2, 27:33].any(axis=1).all()
        assert not every[:, :27].any() and not every[:, 33:].any()
        if apex_nearer:
            assert not inward.any()
        else:
            assert inward[2:-2, 27:33].any(axis=1).all()
            assert not inward[:, :27].any() and not inward[:, 33:].any()


def test_concave_creases_keep_the_boxes_faces_whole_and_their_contacts():
    # A rendered scene's boxes: the any-kind cut marks their own edges inside them, the
    # concave one next to nothing there, and it keeps most creases elsewhere (the boxes on the
    # floor, the floor against the wall).
    for T in (pose(0.0, 0.0, 0.0), pose(0.5, 0.6, -20.0), pose(0.3, 0.2, 30.0)):
        frame, instance = render(T)
        depth, small = downscaled_depth(frame.depth_m, frame.intrinsics, 160)
        points, valid = backproject(depth, small.K), depth > 0
        inside = cv2.erode((instance[1::2, 1::2] > 0).astype(np.uint8), np.ones((5, 5))) > 0
        every = normal_edges(points, valid, 30.0)
        inward = normal_edges(points, valid, 30.0, concave_only=True)
        assert (every & inside).sum() > 20
        assert (inward & inside).sum() <= 0.05 * (every & inside).sum()
        assert (inward & ~inside).sum() >= 0.5 * (every & ~inside).sum()


@pytest.mark.parametrize("kind", ["any", "concave"])
def test_the_crease_kind_reaches_the_cut(kind, monkeypatch):
    calls = []
    real = geometric.normal_edges

    def spy(*args, **kwargs):
        calls.append(kwargs["concave_only"])
        return real(*args, **kwargs)

    monkeypatch.setattr(geometric, "normal_edges", spy)
    GeometricProposals(width=160, crease_kind=kind).propose(render(pose(0.0, 0.0, 0.0))[0])
    assert calls == [kind == "concave"]
    with pytest.raises(ValueError, match="crease_kind"):
        GeometricProposals(crease_kind="convex")


def test_structure_is_the_floor_and_wall():
    # RANSAC takes the whole floor and wall, and of the objects only the rows within the
    # inlier distance of the floor.
    frame, instance = render(pose(0.0, 0.0, 0.0))
    source = GeometricProposals(width=160)
    depth, small = downscaled_depth(frame.depth_m, frame.intrinsics, 160)
    valid = depth > 0
    structure = source.structure(backproject(depth, small.K), valid)
    on_object = instance[1::2, 1::2] > 0
    assert structure[on_object].mean() < 0.1
    assert structure[valid & ~on_object].mean() > 0.99


@pytest.mark.parametrize("extent_of", ["inliers", "largest_piece"])
def test_a_plane_is_structure_by_its_extent_or_its_largest_piece(extent_of):
    # Twelve 6x6 px patches (about 7 cm each at 2 m) on one plane spread over 1.5 x 1 m, the
    # slices a plane through a shelf's objects cuts: structure by their spread, kept by their
    # largest piece; the same plane seen whole is a wall either way.
    K = np.array([[160.0, 0, 79.5], [0, 160.0, 59.5], [0, 0, 1]])
    patches = np.zeros((120, 160), np.float32)
    for top in (10, 50, 90):
        for left in (10, 55, 100, 145):
            patches[top : top + 6, left : left + 6] = 2.0
    whole = np.full((120, 160), 2.0, np.float32)
    wall = patches.copy()  # a 0.9 x 0.75 m piece of the plane among the patches
    wall[40:100, 30:102] = 2.0
    source = GeometricProposals(width=160, plane_extent_of=extent_of)
    for depth, taken in ((patches, extent_of == "inliers"), (whole, True), (wall, True)):
        structure = source.structure(backproject(depth, K), depth > 0)
        assert structure[depth > 0].all() == taken and structure[depth > 0].any() == taken
    with pytest.raises(ValueError, match="plane_extent_of"):
        GeometricProposals(plane_extent_of="pieces")


def test_a_plane_scored_on_a_sample_takes_its_inliers_from_every_point():
    # A tilted plane's points (2 mm noise) among points 5-50 cm off it: RANSAC on 500 of the
    # 20,000 finds the plane, and every plane point, and only those, are its inliers.
    rng = np.random.default_rng(1)
    normal = np.array([0.1, -0.95, 0.3]) / np.linalg.norm([0.1, -0.95, 0.3])
    basis = np.linalg.svd(normal[None])[2][1:]
    on = rng.uniform(-2, 2, (12000, 2)) @ basis + rng.normal(0, 0.002, (12000, 1)) * normal
    off = rng.uniform(-2, 2, (8000, 2)) @ basis
    off += rng.choice([-1, 1], (8000, 1)) * rng.uniform(0.05, 0.5, (8000, 1)) * normal
    points = np.concatenate([on, off]) + [0.3, 1.2, 2.5]
    source = GeometricProposals(ransac_points=500)
    inliers = source.plane_inliers(points, np.random.default_rng(0))
    assert np.array_equal(inliers, np.arange(12000))


def test_segments_too_small_for_the_size_filter_are_skipped():
    mask = np.zeros((60, 80), bool)
    mask[5:9, 5:9] = True  # 16 px wide at scale 4: under 640x480's 33 px
    mask[20:32, 30:42] = True
    depth = np.full(mask.shape, 2.0, np.float32)
    full = np.full((240, 320), 2.0, np.float32)
    every, _ = segment_boxes(mask, depth, full, 4.0, 6)
    assert large_enough(every, 640, 480).tolist() == [False, True]
    kept, _ = segment_boxes(mask, depth, full, 4.0, 6, (33.3, 33.3))
    np.testing.assert_array_equal(kept, every[1:])
