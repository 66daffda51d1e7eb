"""What moved: matching objects of two scans and scoring the verdicts."""

from __future__ import annotations

import numpy as np

from discovery.moved import changes, moved_scores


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


def test_moved_scores():
    reported = {1: "moved", 2: "stayed", 3: "moved", 4: "stayed", 5: "missing"}
    # 7 moved but is in no object map; 5 moved, is in both maps, and was reported missing.
    s = moved_scores(reported, truly_moved={1, 2, 5, 7}, present={1, 2, 3, 4, 5})
    assert s["precision"] == 0.5 and s["recall"] == 1 / 3 and s["truly_moved"] == 3
    assert s["judged"] == 5
    assert moved_scores({}, {1}, {1})["precision"] is None
