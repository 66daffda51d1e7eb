import numpy as np
import pytest

from mapping.frame import Intrinsics
from mapping.geometry import box_iou, make_T
from perception.association import (
    AssociationRule,
    BoxPoints,
    DepthView,
    associate,
    associate_pair,
    covisible_pairs,
    matched,
    projected_boxes,
    sampled_points,
)
from tests.perception.scene import FLAT, flat_view, pose, render


def test_paper_rule_on_a_hand_built_case_gives_the_papers_result():
    # Moving the camera 0.2 m right moves a point 2 m away 100 * 0.2 / 2 = 10 px left.
    view_k, view_l = flat_view(0.0), flat_view(0.2)
    boxes_k = np.array([[100, 100, 140, 140], [20, 20, 60, 60]], np.float32)
    boxes_l = np.array(
        [
            [90, 100, 130, 140],  # the projection exactly: IoU 1
            [120, 100, 160, 140],  # overlaps the projection at IoU 400/2800 = 0.143 > 0.1
            [0, 150, 40, 190],  # overlaps nothing
        ],
        np.float32,
    )
    rule = AssociationRule.paper()
    points_k = BoxPoints(view_k, boxes_k, rule.foreground_m)
    projected, exists, _ = projected_boxes(points_k, view_k.T_world_cam, view_l)
    np.testing.assert_allclose(projected[0], [90, 100, 130, 140])
    np.testing.assert_allclose(projected[1], [10, 20, 50, 60])
    assert exists.all()
    points_l = BoxPoints(view_l, boxes_l, rule.foreground_m)
    i, j, iou = associate_pair(points_k, points_l, view_k, view_l, boxes_k, boxes_l, rule)
    # Box 0 matches both l boxes above 0.1: only the highest-IoU pair is kept. Box 1's
    # projection [10,20,50,60] overlaps none of l's boxes.
    assert list(zip(i, j)) == [(0, 0)]
    np.testing.assert_allclose(iou, [1.0])


def _associated(view_k, view_l, boxes_k, boxes_l, rule):
    return associate_pair(
        BoxPoints(view_k, boxes_k, rule.foreground_m),
        BoxPoints(view_l, boxes_l, rule.foreground_m),
        view_k,
        view_l,
        boxes_k,
        boxes_l,
        rule,
    )


def test_paper_rule_keeps_a_weak_match_above_its_threshold():
    view_k, view_l = flat_view(0.0), flat_view(0.2)
    boxes_k = np.array([[100, 100, 140, 140]], np.float32)
    boxes_l = np.array([[120, 100, 160, 140]], np.float32)  # IoU 0.143 with the projection
    i, j, iou = _associated(view_k, view_l, boxes_k, boxes_l, AssociationRule.paper())
    assert list(zip(i, j)) == [(0, 0)]
    assert iou[0] == pytest.approx(400 / 2800)
    # The improved rule asks for more overlap.
    assert len(_associated(view_k, view_l, boxes_k, boxes_l, AssociationRule())[0]) == 0


def test_greedy_and_mutual_matching():
    iou = np.array([[0.9, 0.5], [0.8, 0.2]])
    i, j = matched(iou, 0.1, mutual=False)
    assert sorted(zip(i, j)) == [(0, 0), (1, 1)]
    i, j = matched(iou, 0.1, mutual=True)
    assert list(zip(i, j)) == [(0, 0)]


def test_projected_box_equals_the_renderers_visible_box():
    T_k, T_l = pose(0.0, 0.0, 0.0), pose(0.3, -0.4, 12.0)
    frame_k, instance_k = render(T_k, 0)
    frame_l, _ = render(T_l, 1)
    view_k = DepthView.of(frame_k.depth_m, frame_k.intrinsics, T_k, 320)
    view_l = DepthView.of(frame_l.depth_m, frame_l.intrinsics, T_l, 320)
    visible_l = {b.instance_id: b.box_xyxy_px for b in frame_l.boxes}
    for box in frame_k.boxes:
        # Only the object's own pixels: the renderer's mask stands in for the foreground.
        mask = np.where(instance_k == box.instance_id, frame_k.depth_m, 0.0).astype(np.float32)
        own = DepthView(mask, view_k.intrinsics, 1.0, T_k)
        points = BoxPoints(own, np.array([box.box_xyxy_px]), None)
        projected, exists, _ = projected_boxes(points, T_k, view_l, occlusion=(0.05, 0.03))
        assert exists[0]
        np.testing.assert_allclose(projected[0], visible_l[box.instance_id], atol=3.0)


@pytest.mark.parametrize("rule", [AssociationRule(), AssociationRule.paper()])
def test_two_rendered_frames_recover_the_true_pairs(rule):
    poses = [pose(0.0, 0.0, 0.0), pose(0.4, 0.3, -10.0)]
    frames = [render(T, n)[0] for n, T in enumerate(poses)]
    views = [DepthView.of(f.depth_m, f.intrinsics, f.T_world_cam, 160) for f in frames]
    boxes = [np.array([b.box_xyxy_px for b in f.boxes], np.float32) for f in frames]
    ids = [[b.instance_id for b in f.boxes] for f in frames]
    assert sorted(ids[0]) == sorted(ids[1]) == [1, 2, 3]
    frame_pairs = covisible_pairs(views, min_overlap=0.3)
    assert frame_pairs.tolist() == [[0, 1]]
    pairs = associate(views, boxes, [0, len(boxes[0])], frame_pairs, rule)
    instance_of = ids[0] + ids[1]
    found = sorted((instance_of[a], instance_of[b]) for a, b in zip(pairs.a, pairs.b))
    assert found == [(1, 1), (2, 2), (3, 3)]


def test_a_frame_s_overlap_sample_does_not_depend_on_which_other_frames_are_posed():
    poses = [pose(0.0, 0.0, 0.0), pose(0.2, 0.0, 5.0), pose(0.4, 0.3, -10.0)]
    frames = [render(T, n)[0] for n, T in enumerate(poses)]
    views = [DepthView.of(f.depth_m, f.intrinsics, f.T_world_cam, 80) for f in frames]
    lost = [views[0], DepthView(views[1].depth_m, views[1].intrinsics, views[1].scale, None),
            views[2]]  # fmt: skip
    every, some = sampled_points(views, 50), sampled_points(lost, 50)
    assert sorted(every) == [0, 1, 2] and sorted(some) == [0, 2]
    np.testing.assert_array_equal(every[2], some[2])
    assert len(every[2]) == 50 and not np.array_equal(every[0], every[2])
    assert [p for p in covisible_pairs(views).tolist() if 1 not in p] == covisible_pairs(
        lost
    ).tolist()


def test_frames_facing_away_are_not_paired():
    poses = [pose(0.0, 0.0, 0.0), pose(0.0, 0.0, 180.0)]
    frames = [render(T, n)[0] for n, T in enumerate(poses)]
    views = [DepthView.of(f.depth_m, f.intrinsics, f.T_world_cam, 80) for f in frames]
    assert len(covisible_pairs(views)) == 0


def test_an_occluded_box_is_not_projected():
    # A near wall (1 m) in frame l hides everything the 2 m wall of frame k shows.
    view_k = flat_view(0.0)
    near = DepthView(np.full((200, 200), 1.0, np.float32), FLAT, 1.0, view_k.T_world_cam)
    points = BoxPoints(view_k, np.array([[80, 80, 120, 120]], np.float32), 0.3)
    _, exists, _ = projected_boxes(points, view_k.T_world_cam, near, (0.05, 0.03), 0.5)
    assert not exists[0]
    _, exists, _ = projected_boxes(points, view_k.T_world_cam, near)
    assert exists[0]  # the paper's rule has no occlusion check


def test_box_iou_of_projection_is_symmetric_for_the_improved_rule():
    view_k, view_l = flat_view(0.0), flat_view(0.2)
    boxes_k = np.array([[100, 100, 140, 140]], np.float32)
    boxes_l = np.array([[90, 100, 130, 140]], np.float32)
    i, j, iou = _associated(view_k, view_l, boxes_k, boxes_l, AssociationRule())
    assert list(zip(i, j)) == [(0, 0)]
    assert iou[0] == pytest.approx(box_iou(boxes_l, boxes_l)[0, 0])


def test_candidate_cameras_are_those_every_pair_checked_finds():
    from scipy.spatial.transform import Rotation

    from perception.association import _near_alike_later

    rng = np.random.default_rng(4)
    n = 300
    poses = np.stack([
        make_T(Rotation.from_euler("y", rng.uniform(-180, 180), degrees=True).as_matrix(),
               rng.uniform(-6, 6, 3) * [1, 0.1, 1])
        for _ in range(n)
    ])  # fmt: skip
    poses[7] = poses[3]  # a grid scan's cameras share centres
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    near = np.linalg.norm(centres[:, None] - centres[None], axis=2) <= 3.0
    alike = axes @ axes.T >= np.cos(np.radians(70.0))
    want = [np.flatnonzero(near[a, a + 1 :] & alike[a, a + 1 :]) + a + 1 for a in range(n)]
    got = _near_alike_later(poses, 3.0, 70.0)
    assert len(got) == n and sum(map(len, want)) > n
    assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert 7 in got[3]


def test_box_centres_lie_on_their_objects_from_any_viewpoint():
    # Each object's place, seen from two poses, lies inside its box and the two agree.
    from mapping.geometry import transform_points
    from tests.perception.scene import OBJECTS

    places = {}
    for n, T in enumerate([pose(0.0, 0.0, 0.0), pose(0.4, 0.3, -10.0)]):
        frame, _ = render(T, n)
        view = DepthView.of(frame.depth_m, frame.intrinsics, T, 160)
        boxes = np.array([b.box_xyxy_px for b in frame.boxes], np.float32)
        centres = transform_points(T, BoxPoints(view, boxes, 0.15).centres_m())
        for b, c in zip(frame.boxes, centres):
            places.setdefault(b.instance_id, []).append(c)
    for instance, corner, size in OBJECTS:
        a, b = places[instance]
        assert np.all(a >= np.array(corner) - 0.02) and np.all(a <= np.add(corner, size) + 0.02)
        assert np.linalg.norm(a - b) < 0.1


def test_a_box_without_depth_has_no_centre():
    view = flat_view(0.0)
    empty = DepthView(np.zeros((200, 200), np.float32), FLAT, 1.0, view.T_world_cam)
    boxes = np.array([[80, 80, 120, 120]], np.float32)
    assert np.isnan(BoxPoints(empty, boxes, 0.15).centres_m()).all()
    np.testing.assert_allclose(BoxPoints(view, boxes, 0.15).centres_m()[0, 2], 2.0)


def test_projected_boxes_of_boxes_with_and_without_points():
    # Frame l 0.5 m to the right of k, both facing the same 2 m wall: k's points move 25 px
    # left in l; a box beyond the image holds no points and is not projected.
    view_k, view_l = flat_view(0.0), flat_view(0.5)
    boxes = np.array([[80, 80, 120, 120], [300, 300, 340, 340], [40, 60, 100, 90]], np.float32)
    points = BoxPoints(view_k, boxes, None)
    projected, exists, depth = projected_boxes(points, view_k.T_world_cam, view_l)
    assert exists.tolist() == [True, False, True]
    np.testing.assert_allclose(projected[[0, 2]], boxes[[0, 2]] - [25, 0, 25, 0], atol=1e-6)
    np.testing.assert_allclose(depth[[0, 2]], 2.0)


def test_box_points_are_the_pixels_whose_centres_lie_inside_each_box():
    # Downscaled 4x: a pixel belongs to a box where its centre, in full-size pixels, lies in
    # it; the front cut keeps what lies within foreground_m of the box's 10th depth percentile.
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 4.0, (30, 40)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    small = Intrinsics(width=40, height=30, fx=50.0, fy=50.0, cx=19.5, cy=14.5)
    view = DepthView(depth, small, 4.0, np.eye(4))
    xy = rng.uniform(-20, 150, (40, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(0, 60, (40, 2))], 1)
    boxes[20:] = boxes[20:].round()  # edges on pixel centres: ties at the box's edges
    boxes[0] = [8.0, 8.0, 8.0, 40.0]  # empty: no width
    v, u = np.nonzero(depth > 0)
    u_full, v_full, z = (u + 0.5) * 4 - 0.5, (v + 0.5) * 4 - 0.5, depth[v, u].astype(np.float64)
    for foreground in (None, 0.3):
        points = BoxPoints(view, boxes, foreground)
        for i, (x0, y0, x1, y1) in enumerate(boxes):
            inside = (u_full >= x0 - 0.5) & (u_full < x1 - 0.5)
            want = np.flatnonzero(inside & (v_full >= y0 - 0.5) & (v_full < y1 - 0.5))
            if foreground is not None and len(want):
                want = want[z[want] <= np.percentile(z[want], 10) + foreground]
            got = points.index[points.starts[i] : points.starts[i + 1]]
            assert np.array_equal(got, want)
            mean = z[want].mean() if len(want) else np.nan
            assert np.array_equal(points.depth_m[i], mean, equal_nan=True)
    assert len(BoxPoints(view, boxes, 0.3).index) > 100


def test_tenth_percentiles_of_runs_are_numpys_to_the_bit():
    from perception.association import _tenth_percentiles

    rng = np.random.default_rng(5)
    counts = np.concatenate([np.arange(200), rng.integers(200, 2000, 20)])
    values = rng.uniform(0.5, 6.0, counts.sum())
    got = _tenth_percentiles(values, counts)
    runs = np.split(values, np.cumsum(counts)[:-1])
    want = [np.percentile(run, 10) if len(run) else np.nan for run in runs]
    assert np.array_equal(got, want, equal_nan=True)
