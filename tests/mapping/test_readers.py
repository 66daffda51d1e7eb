from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import mapping
from mapping.readers import detect_format, open_sequence
from tests.mapping.builders import raises_input_error, write_avd, write_tum


def test_detects_avd_and_tum(tmp_path):
    assert detect_format(write_avd(tmp_path / "avd", n=1)) == "avd"
    assert detect_format(write_tum(tmp_path / "tum")) == "tum"


def test_missing_folder(tmp_path):
    with raises_input_error(tmp_path / "nope", match="does not exist; expected"):
        detect_format(tmp_path / "nope")
    with raises_input_error(tmp_path / "nope", match="does not exist"):
        open_sequence(tmp_path / "nope")


def test_file_instead_of_folder(tmp_path):
    path = tmp_path / "rgb.txt"
    path.write_text("")
    with raises_input_error(path, match="is a file"):
        open_sequence(path)


def test_empty_folder(tmp_path):
    with raises_input_error(tmp_path, match="folder is empty; expected an AVD .* or a TUM"):
        open_sequence(tmp_path)


def test_neither_layout(tmp_path):
    (tmp_path / "rgb.txt").write_text("0 a.png\n")  # depth.txt missing
    with raises_input_error(tmp_path, match="jpg_rgb/.*rgb.txt, depth.txt"):
        open_sequence(tmp_path)


def test_open_sequence_dispatches(tmp_path):
    assert open_sequence(write_avd(tmp_path / "avd", n=2)).format == "avd"
    tum = write_tum(tmp_path / "tum")
    assert open_sequence(tum).format == "tum"
    assert len(open_sequence(tum, format="tum")) == 4


def test_options_reach_the_readers(tmp_path):
    tum = write_tum(tmp_path / "tum", rgb_times=(0.0, 1.0), depth_times=(0.03, 1.0))
    assert len(open_sequence(tum, association_tolerance_s=0.05, resize_width=16)) == 2
    assert open_sequence(tum, resize_width=16).intrinsics.width == 16
    avd = write_avd(tmp_path / "avd", n=1)
    # TUM's options are ignored for AVD, the shared ones are passed on.
    seq = open_sequence(avd, depth_factor=1000, resize_width=16, undistort=False)
    assert seq.intrinsics.width == 16 and not seq.undistort


def test_unknown_option_is_a_type_error(tmp_path):
    with pytest.raises(TypeError, match="resize"):
        open_sequence(write_tum(tmp_path), resize=3)


def test_unknown_format(tmp_path):
    folder = write_tum(tmp_path)
    with raises_input_error(folder, match="unknown format 'kitti'"):
        open_sequence(folder, format="kitti")


def test_explicit_format_that_does_not_fit(tmp_path):
    folder = write_tum(tmp_path)
    with raises_input_error(folder / "jpg_rgb"):
        open_sequence(folder, format="avd")


def test_import_mapping_alone():
    code = (
        "import sys, mapping; "
        "top = ('perception', 'discovery', 'tools'); "
        "bad = [m for m in sys.modules if m.split('.')[0] in top]; "
        "assert not bad, bad; print(mapping.open_sequence.__module__)"
    )
    root = str(Path(mapping.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": root}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env, cwd=root
    )
    assert out.stdout.strip() == "mapping.readers"
