"""``ssod rerun``: a run folder as a Rerun recording that Rerun itself verifies and reads."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

rr = pytest.importorskip("rerun", reason="rerun-sdk is the optional extra ssod[rerun]")


def _rerun_cli(*args: str | Path) -> str:
    binary = Path(sys.executable).parent / "rerun"
    done = subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout + done.stderr


def test_a_run_becomes_a_recording_of_its_frames_boxes_trajectory_and_map(scans, ssod, tmp_path):
    out = tmp_path / "g1.rrd"
    code, stdout, err = ssod("rerun", scans / "g1", "--out", out, "--every", "4")
    assert code == 0, err
    assert "wrote" in stdout and not list(tmp_path.glob(".*partial"))
    assert "verified without error" in _rerun_cli("rrd", "verify", out)
    printed = _rerun_cli("rrd", "print", out)
    for entity in ("world/trajectory", "world/map", "world/camera/image",
                   "world/camera/image/proposals"):  # fmt: skip
        assert entity in printed, entity


def test_rerun_on_a_folder_that_is_no_run_is_one_clear_error(ssod, tmp_path):
    code, _, err = ssod("rerun", tmp_path, "--out", tmp_path / "x.rrd")
    assert code == 2 and "not a run folder" in err
    assert not (tmp_path / "x.rrd").exists()
