from __future__ import annotations

import threading
import time
from itertools import islice

import numpy as np
import pytest

from mapping.tum import read_tum
from tests.mapping.builders import raises_input_error, write_tum

TIMES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)


def _readers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("ssod-reader")]


def test_frames_read_ahead_equal_frames_read_one_by_one(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=TIMES))
    for ahead in (0, 1, 4, 10):
        frames = list(seq.frames(ahead=ahead))
        assert [f.index for f in frames] == list(range(len(TIMES)))
        for f in frames:
            one = seq.frame(f.index)
            np.testing.assert_array_equal(f.rgb, one.rgb)
            np.testing.assert_array_equal(f.depth_m, one.depth_m)
    assert [f.index for f in seq] == list(range(len(TIMES)))


def test_frames_follow_the_given_indices(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=TIMES))
    assert [f.index for f in seq.frames([4, 1, 1, 5])] == [4, 1, 1, 5]
    assert [f.index for f in seq.frames(i for i in (2, 0))] == [2, 0]
    assert list(seq.frames([])) == []


def test_a_bad_frame_read_ahead_fails_where_it_is_reached(tmp_path):
    folder = write_tum(tmp_path, rgb_times=TIMES)
    bad = folder / "rgb" / "0.300000.png"
    bad.write_bytes(b"not a png")
    seq = read_tum(folder)
    frames = seq.frames(ahead=4)
    assert [f.index for f in islice(frames, 3)] == [0, 1, 2]
    with raises_input_error(bad):
        next(frames)
    assert not _readers()


def test_a_consumer_that_stops_leaves_no_reader_behind(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=TIMES))
    frames = seq.frames(ahead=3)
    assert next(frames).index == 0
    frames.close()
    assert not _readers()
    assert next(iter(seq)).index == 0  # an abandoned iterator is closed when collected
    assert not _readers()


def test_an_error_drawing_the_next_index_arrives_after_the_frames_before_it(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=TIMES))

    def indices():
        yield from (0, 1, 2)
        raise KeyError("no pose for frame 3")

    frames = seq.frames(indices(), ahead=2)
    assert [f.index for f in islice(frames, 3)] == [0, 1, 2]
    with pytest.raises(KeyError, match="no pose"):
        next(frames)
    assert not _readers()


def test_ahead_bounds_the_frames_read_before_they_are_wanted(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=TIMES))
    asked: list[int] = []
    read = seq.frame
    seq.frame = lambda i: (asked.append(i), read(i))[1]
    for ahead in (0, 2):
        asked.clear()
        frames = seq.frames(ahead=ahead)
        assert next(frames).index == 0
        deadline = time.monotonic() + 5
        while len(asked) < ahead + 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # room for a read too many
        assert asked == list(range(ahead + 1))  # frame 0 and the `ahead` after it
        frames.close()
    with pytest.raises(ValueError, match="ahead"):
        next(seq.frames(ahead=-1))
