import numpy as np
import pytest

from perception.objectness import ObjectCues, object_cues

FX = 500.0


def _wall_with_object():
    """A wall 3 m away and a 0.2 m square object 1 m in front of it, centred at (320, 240)."""
    depth = np.full((480, 640), 3.0)
    half = int(round(0.1 * FX / 2.0))  # 0.1 m at 2 m depth, in pixels
    depth[240 - half : 240 + half, 320 - half : 320 + half] = 2.0
    return depth, np.array([320 - half, 240 - half, 320 + half, 240 + half], np.float64)


def test_an_object_in_front_of_a_wall_stands_out_and_has_its_size():
    depth, box = _wall_with_object()
    cues = object_cues(depth, FX, box[None])
    assert cues.standout[0] == pytest.approx(1.0)
    assert cues.extent_m[0] == pytest.approx(0.2, abs=0.01)


def test_a_patch_of_wall_does_not_stand_out():
    depth, _ = _wall_with_object()
    cues = object_cues(depth, FX, np.array([[20.0, 20.0, 120.0, 100.0]]))
    assert cues.standout[0] == 0.0
    assert cues.extent_m[0] == pytest.approx(3.0 * 100 / FX, rel=0.01)


def test_object_like_needs_both_cues_and_depth():
    cues = ObjectCues(np.array([0.2, 0.2, 1.5, np.nan]), np.array([0.9, 0.1, 0.9, 0.9]))
    assert cues.object_like(0.35, 0.3).tolist() == [True, False, False, False]


def test_a_box_without_depth_has_no_extent():
    cues = object_cues(np.zeros((100, 100)), FX, np.array([[10.0, 10.0, 50.0, 50.0]]))
    assert np.isnan(cues.extent_m[0]) and cues.standout[0] == 0.0
