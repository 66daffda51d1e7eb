"""Fuzzed readers: whatever bytes a file holds, the reader returns or raises one InputError
line naming the file; never another exception, never a hang (hypothesis' deadline)."""

from __future__ import annotations

import json
import math
import tempfile
from datetime import timedelta
from pathlib import Path

import numpy as np
import scipy.io
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mapping.annotations import read_avd_annotations, read_instance_map
from mapping.avd import read_cameras_txt, read_image_structs
from mapping.errors import InputError
from mapping.tum import read_file_list, read_groundtruth, read_intrinsics_file

FUZZ = settings(max_examples=60, deadline=timedelta(seconds=5),
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip

# Tokens a text format meets in the wild, and the odd ones.
numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "0x10", "1,5", "", "-0"]),
)
words = st.one_of(st.sampled_from(["#", "PINHOLE", "OPENCV", "rgb/1.png", "depth/1.png", "a b",
                                   "fx:", "{", "]", "\t", "\x00", "é"]),
                  st.text(max_size=12))  # fmt: skip
lines = st.lists(st.one_of(numbers, words), max_size=10).map(" ".join)
texts = st.one_of(st.lists(lines, max_size=12).map("\n".join), st.text(max_size=200))
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-5, 10**6), st.text(max_size=8),
              st.floats(allow_nan=False, allow_infinity=False)),
    lambda inner: st.one_of(st.lists(inner, max_size=5),
                            st.dictionaries(st.text(max_size=8), inner, max_size=5)),
    max_leaves=30,
)  # fmt: skip
boxes = st.lists(st.one_of(st.integers(-10, 2000), st.floats(allow_nan=True), st.text(max_size=3)),
                 min_size=0, max_size=7)  # fmt: skip
annotation_files = st.one_of(
    json_values,
    st.dictionaries(st.sampled_from(["000110000010101.jpg", "x.jpg"]),
                    st.fixed_dictionaries({"bounding_boxes": st.lists(boxes, max_size=3)},
                                          optional={"forward": json_values,
                                                    "rotate_ccw": json_values}),
                    max_size=2),
)  # fmt: skip


def says_why(read, content: str | bytes, name: str, extra: dict[str, str] | None = None):
    """``read`` of a file holding ``content``: its result, or None after one InputError line
    naming a file."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        for other, text in (extra or {}).items():
            (Path(tmp) / other).write_text(text)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content, encoding="utf-8", errors="surrogatepass")
        try:
            return read(path)
        except InputError as err:
            message = str(err)
            assert "\n" not in message and message.startswith(tmp), message
            return None


@FUZZ
@given(texts)
def test_tum_file_lists(content):
    says_why(read_file_list, content, "rgb.txt", {"1.png": "x"})


@FUZZ
@given(texts)
def test_tum_trajectories(content):
    got = says_why(read_groundtruth, content, "groundtruth.txt")
    if got is not None:
        times, poses = got
        assert len(times) == len(poses) and np.all(np.diff(times) > 0)
        assert np.all(np.isfinite(poses))


@FUZZ
@given(st.one_of(texts, st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "model",
                                                         "distortion", "depth_factor", "x"]),
                                        json_values, max_size=8).map(json.dumps)))  # fmt: skip
def test_intrinsics_files(content):
    got = says_why(read_intrinsics_file, content, "intrinsics.yaml")
    if got is not None:
        assert all(math.isfinite(got[k]) for k in ("fx", "fy", "cx", "cy"))


@FUZZ
@given(texts)
def test_colmap_cameras(content):
    says_why(read_cameras_txt, content, "cameras.txt")


@FUZZ
@given(texts)
def test_instance_maps(content):
    says_why(lambda path: read_instance_map(path.parent), content, "instance_id_map.txt")


@FUZZ
@given(st.one_of(annotation_files.map(json.dumps), texts))
def test_avd_annotations(content):
    says_why(lambda path: read_avd_annotations(path, {}), content, "annotations.json")


@FUZZ
@given(st.binary(max_size=400))
def test_image_structs_of_random_bytes(content):
    says_why(read_image_structs, b"MATLAB 5.0 MAT-file" + content, "image_structs.mat")


mat_values = st.one_of(
    st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=6),
    st.lists(st.floats(-10, 10), max_size=6).map(np.array),
)  # fmt: skip


@FUZZ
@given(
    st.dictionaries(st.sampled_from(["image_name", "R", "t", "world_pos", "direction", "x"]),
                    mat_values, max_size=5),
    st.one_of(mat_values, st.just(1000.0)),
)  # fmt: skip
def test_image_structs_of_odd_variables(struct, scale):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "image_structs.mat"
        try:
            scipy.io.savemat(path, {"image_structs": [struct], "scale": scale})
        except (TypeError, ValueError):
            assume(False)  # scipy cannot write this one: not the reader's concern
        content = path.read_bytes()
    says_why(read_image_structs, content, "image_structs.mat")
