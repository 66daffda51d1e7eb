"""The object map's choice of objects (furniture dropped before the merge, unions kept sized)
and what moved's depth check."""

from __future__ import annotations

import numpy as np
import pytest

from discovery.objectmap import geometry_of, merged_groups
from tools.config import ObjectMapConfig, SsodConfig
from tools.objects_stage import object_groups, place_evidences


def _box(rng, centre, sides, n=4000):
    return rng.uniform(-np.asarray(sides) / 2, np.asarray(sides) / 2, (n, 3)) + centre


def _shapes(raw):
    return {c: geometry_of(np.concatenate(p)) for c, p in raw.items()}


def test_a_shelf_is_dropped_and_the_object_on_it_kept_whole():
    rng = np.random.default_rng(0)
    raw = {
        0: [_box(rng, [0, 0, 0.5], [1.2, 0.4, 1.0], 20000)],  # a shelf
        1: [_box(rng, [0.1, 0, 0.6], [0.1, 0.1, 0.2])],  # a bottle on it
        2: [_box(rng, [0.11, 0.01, 0.6], [0.1, 0.1, 0.2])],  # the bottle, another cluster
    }
    groups, oversized = object_groups(_shapes(raw), raw, ObjectMapConfig())
    assert oversized == [0]
    assert [g for g, _ in groups] == [[1, 2]]
    assert np.max(groups[0][1].aabb_max_m - groups[0][1].aabb_min_m) < 0.3


def test_clusters_whose_union_is_not_object_sized_stay_apart():
    rng = np.random.default_rng(1)
    raw = {
        3: [_box(rng, [0, 0, 0], [0.5, 0.1, 0.1])],
        4: [_box(rng, [0.3, 0, 0], [0.5, 0.1, 0.1])],  # IoU 0.25 with 3; together 0.8 m
        5: [_box(rng, [2, 0, 0], [0.1, 0.1, 0.1], 20)],  # under min_points
    }
    cfg = ObjectMapConfig(merge_overlap=0.2)
    shapes = _shapes(raw)
    assert merged_groups([shapes[3], shapes[4]], cfg.merge_overlap) == [[0, 1]]  # they would merge
    groups, oversized = object_groups(shapes, raw, cfg)
    assert [g for g, _ in groups] == [[3], [4]] and oversized == []


def test_without_scan_b_s_frames_what_moved_falls_back_to_matching(tmp_path):
    with pytest.warns(UserWarning, match="judged by matching alone"):
        found = place_evidences(tmp_path / "b", {0: np.zeros((5, 3))}, [0], np.eye(4),
                                SsodConfig())  # fmt: skip
    assert found == {}
