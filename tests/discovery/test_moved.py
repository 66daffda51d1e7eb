"""What moved: matching objects of two scans and scoring the verdicts."""

from __future__ import annotations

import numpy as np

from discovery.moved import (
    Change,
    PlaceEvidence,
    changes,
    covering_box,
    emptied,
    held,
    looks_alike,
    looks_unlike,
    moved_scores,
    place_evidence,
    stayed_in_place,
    taken_places,
)
from tests.perception.scene import flat_view


def _unit(rng, n, dim=8):
    v = rng.normal(size=(n, dim))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_stayed_moved_missing_and_new():
    rng = np.random.default_rng(0)
    emb = _unit(rng, 4)
    cen = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    # B sees objects 0 (same place), 1 (moved 0.5 m), 3 (moved across the room) and a new one;
    # object 2 is gone.
    new = _unit(rng, 1)
    emb_b = np.vstack([emb[[3, 0, 1]] + 0.01, new])
    cen_b = np.array([[3, 4, 0], [0.02, 0, 0], [1.5, 0, 0], [9, 9, 0]], float)
    found = changes(emb, cen, emb_b, cen_b)
    by_a = {c.a: c for c in found if c.a is not None}
    assert by_a[0].status == "stayed" and by_a[0].b == 1
    assert by_a[1].status == "moved" and abs(by_a[1].distance_m - 0.5) < 1e-9
    assert by_a[3].status == "moved" and by_a[3].b == 0
    assert by_a[2].status == "missing" and by_a[2].b is None
    assert [c.b for c in found if c.status == "new"] == [3]


def test_position_settles_look_alikes():
    rng = np.random.default_rng(1)
    twin = _unit(rng, 1)
    emb = np.vstack([twin, twin + 0.01])  # two copies of one product
    cen = np.array([[0, 0, 0], [2, 0, 0]], float)
    found = changes(emb, cen, emb[::-1], cen[::-1])
    assert all(c.status == "stayed" for c in found)


def test_a_nearby_object_does_not_take_the_match_of_one_that_moved_far():
    # Object 0 moved 6 m, near where object 1 stood; object 1 is gone. Its embedding lies a
    # little farther from B's object than object 0's does, and nearness must not make up for it.
    rng = np.random.default_rng(2)
    emb = _unit(rng, 2)
    look = emb[0] + 0.07 * _unit(rng, 1)[0]
    emb[1] = look + 0.13 * _unit(rng, 1)[0]
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    look /= np.linalg.norm(look)
    cen = np.array([[0, 0, 0], [6, 0, 0]], float)
    found = changes(emb, cen, look[None], np.array([[6.3, 0, 0]]))
    by_a = {c.a: c for c in found if c.a is not None}
    assert np.linalg.norm(emb[0] - look) + 0.25 > np.linalg.norm(emb[1] - look) + 0.075
    assert by_a[0].status == "moved" and by_a[0].b == 0
    assert by_a[1].status == "missing"


def test_moved_scores():
    reported = {1: "moved", 2: "stayed", 3: "moved", 4: "stayed", 5: "missing"}
    # 7 moved but is in no object map; 5 moved, is in both maps, and was reported missing.
    s = moved_scores(reported, truly_moved={1, 2, 5, 7}, present={1, 2, 3, 4, 5})
    assert s["precision"] == 0.5 and s["recall"] == 1 / 3 and s["truly_moved"] == 3
    assert s["judged"] == 5
    assert moved_scores({}, {1}, {1})["precision"] is None


def test_place_evidence_meets_a_surface_sees_through_an_empty_place_and_ignores_the_hidden():
    # An object's face 2 m ahead: a view still showing it there meets every point; one that
    # sees a wall at 3 m looks through the place; one with a nearer surface learns nothing.
    points = np.array([[x, y, 2.0] for x in (-0.2, 0.0, 0.2) for y in (-0.1, 0.1)])
    assert place_evidence(points, [flat_view(0.0, 2.01)]) == (6, 0)
    assert place_evidence(points, [flat_view(0.0, 3.0)]) == (0, 6)
    assert place_evidence(points, [flat_view(0.0, 1.0)]) == (0, 0)
    behind = points * [1, 1, -1]
    assert place_evidence(behind, [flat_view(0.0, 2.0)]) == (0, 0)
    assert place_evidence(points, [flat_view(0.0, 2.0), flat_view(0.0, 3.0)]) == (6, 6)


def test_an_object_still_seen_in_place_stayed_and_its_look_alike_is_new():
    found = [Change(0, 1, "moved", 0.6), Change(1, None, "missing", None),
             Change(2, 0, "moved", 1.5), Change(3, None, "missing", None)]  # fmt: skip
    evidence = {0: PlaceEvidence(90, 10), 1: PlaceEvidence(60, 40), 2: PlaceEvidence(5, 95),
                3: PlaceEvidence(10, 0)}  # fmt: skip
    out = stayed_in_place(found, evidence, share=0.5, least=50)
    assert [(c.a, c.b, c.status) for c in out] == [
        (0, None, "stayed"), (1, None, "stayed"), (2, 0, "moved"), (3, None, "missing"),
        (None, 1, "new"),
    ]  # fmt: skip


def test_a_move_to_a_place_scan_a_saw_empty_stands_against_the_place_check():
    found = [Change(0, 1, "moved", 2.0), Change(1, 0, "moved", 3.0),
             Change(2, None, "missing", None)]  # fmt: skip
    held_there = {n: PlaceEvidence(90, 10) for n in range(3)}
    # B's object 1 stands where A's depth saw through: it arrived, A's object 0 did move.
    out = stayed_in_place(found, held_there, 0.5, 50, arrived={1})
    assert [(c.a, c.b, c.status) for c in out] == [
        (0, 1, "moved"), (1, None, "stayed"), (2, None, "stayed"), (None, 0, "new"),
    ]  # fmt: skip
    assert [c.status for c in stayed_in_place(found, held_there, 0.5, 50)] == [
        "stayed", "stayed", "stayed", "new", "new",
    ]  # fmt: skip


def test_a_place_is_held_or_emptied_only_on_enough_views():
    assert held(PlaceEvidence(60, 40), 0.5, 50) and not emptied(PlaceEvidence(60, 40), 0.5, 50)
    assert emptied(PlaceEvidence(10, 90), 0.5, 50) and not held(PlaceEvidence(10, 90), 0.5, 50)
    for few in (PlaceEvidence(40, 0), PlaceEvidence(0, 40)):
        assert not held(few, 0.5, 50) and not emptied(few, 0.5, 50)


def test_a_place_looks_like_the_object_on_any_look_within_the_limit():
    assert looks_alike(PlaceEvidence(90, 10, (0.1, 0.9)), 0.8)  # median 0.5
    assert not looks_alike(PlaceEvidence(90, 10, (0.7, 1.5)), 0.8)
    assert not looks_alike(PlaceEvidence(90, 10), 0.8)  # no look, no say


def test_a_place_an_unlike_object_holds_is_taken():
    rng = np.random.default_rng(1)
    emb_a = _unit(rng, 2)
    cen_a = np.array([[0, 0, 0], [1, 0, 0]], float)
    # B: something else 5 cm from A's object 0; A's object 1 itself, 5 cm away.
    emb_b = np.vstack([-emb_a[0], emb_a[1]])
    cen_b = cen_a + [0.05, 0, 0]
    assert taken_places(emb_a, cen_a, emb_b, cen_b, 0.1, 0.8) == {0}
    assert taken_places(emb_a, cen_a, emb_b, cen_b + [0.2, 0, 0], 0.1, 0.8) == set()


def test_a_place_a_larger_unlike_object_covers_is_taken_by_its_points():
    rng = np.random.default_rng(2)
    emb_a = _unit(rng, 1)
    grid = np.stack(np.meshgrid(np.linspace(0, 0.1, 11), np.linspace(0, 0.1, 11)), -1)
    points_a = [np.c_[grid.reshape(-1, 2), np.full(121, 2.0)]]  # a 10 cm face 2 m off
    wide = np.stack(np.meshgrid(np.linspace(0, 0.4, 41), np.linspace(0, 0.1, 11)), -1)
    face_b = np.c_[wide.reshape(-1, 2), np.full(451, 2.01)]  # 40 cm wide, over A's face
    cen_a, cen_b = points_a[0].mean(axis=0)[None], face_b.mean(axis=0)[None]
    assert np.linalg.norm(cen_a - cen_b) > 0.1  # its centroid lies outside the stay radius

    def taken(emb_b, points_b):
        return taken_places(emb_a, cen_a, emb_b, cen_b, 0.1, 0.8, points_a, points_b, 0.04, 0.5)

    assert taken_places(emb_a, cen_a, -emb_a, cen_b, 0.1, 0.8) == set()
    assert taken(-emb_a, [face_b]) == {0}
    assert taken(emb_a, [face_b]) == set()  # alike: A's object itself, matching decides
    assert taken(-emb_a, [face_b + [0, 0, 0.1]]) == set()  # 10 cm behind A's face
    assert taken(-emb_a, [face_b[face_b[:, 0] > 0.12]]) == set()  # beside it: under half
    assert taken(-emb_a, [np.empty((0, 3))]) == set()


def test_a_place_still_filled_by_something_unlike_the_object_is_no_stay():
    found = [Change(0, 1, "moved", 0.6), Change(1, None, "missing", None),
             Change(2, None, "missing", None)]  # fmt: skip
    evidence = {
        0: PlaceEvidence(90, 10, (1.5, 1.4, 0.2, 1.6)),  # another object, proposed in B
        1: PlaceEvidence(90, 10, (0.1, 0.2, 1.5)),  # itself, seen again
        2: PlaceEvidence(90, 10, (1.5, 1.6)),  # too few looks to say
    }
    out = stayed_in_place(found, evidence, 0.5, 50, look_least=3, look_distance=1.2)
    assert [(c.a, c.b, c.status) for c in out] == [
        (0, 1, "moved"), (1, None, "stayed"), (2, None, "stayed"),
    ]  # fmt: skip
    # Without the appearance check, depth alone decides.
    assert not looks_unlike(evidence[0], 0, 1.2)
    assert [c.status for c in stayed_in_place(found, evidence, 0.5, 50)][:3] == ["stayed"] * 3


def test_the_covering_box_is_the_best_overlap_above_the_threshold():
    uv = np.array([[5.0, 10.0], [14.0, 19.0]])  # downscaled pixels 5..14 x 10..19, 2 px wide
    boxes = np.array([[0, 0, 5, 5], [12, 22, 30, 40], [10, 20, 30, 40]], float)
    assert covering_box(uv, 2.0, boxes, 0.5) == 2  # spans the full-size box 10..30 x 20..40
    assert covering_box(uv, 2.0, boxes[:2], 0.5) == 1  # IoU 0.81
    assert covering_box(uv, 2.0, boxes[:2], 0.9) is None
    assert covering_box(uv, 2.0, boxes[:0], 0.5) is None
