"""``ssod map``: a run folder with the trajectory, the fused map and the metrics."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from rich.console import Console

from tools import cli


@pytest.fixture(autouse=True)
def plain_consoles(monkeypatch):
    monkeypatch.setattr(cli, "console", Console(force_terminal=False, no_color=True, width=200))
    monkeypatch.setattr(cli, "errors", Console(stderr=True, force_terminal=False, no_color=True))


def run(capsys, *args):
    with pytest.raises(SystemExit) as exited:
        cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return exited.value.code, out, err


def test_map_estimates_poses_and_writes_the_run_folder(capsys, exact_world, tmp_path):
    out = tmp_path / "run"
    code, stdout, _ = run(capsys, "map", exact_world / "trajectory_1", "--out", out)
    assert code == 0, stdout
    for name in ("config.yaml", "trajectory.tum", "trajectory.kitti", "map.ply", "mesh.ply",
                 "trajectory.png", "metrics.json"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())["mapping"]
    for key in ("ate_rmse_m", "ate_pct_path", "path_length_m", "loops_accepted", "fps"):
        assert key in m
    assert m["ate_rmse_m"] < 0.03
    lines = (out / "trajectory.tum").read_text().splitlines()
    assert m["frames"] == len([line for line in lines if not line.startswith("#")])
    assert "frames/s" in stdout


def test_map_with_ground_truth_poses(capsys, tiny_world, tmp_path):
    code, _, _ = run(capsys, "map", tiny_world / "grid_1", "--out", tmp_path / "r", "--poses", "gt")
    assert code == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())["mapping"]
    assert m["mode"] == "gt" and m["ate_rmse_m"] == 0.0


def test_map_refuses_an_unknown_pose_mode(capsys, tiny_world, tmp_path):
    code, _, err = run(
        capsys, "map", tiny_world / "grid_1", "--out", tmp_path / "r", "--poses", "x"
    )
    assert code == 2 and err.strip().startswith("error:") and "poses" in err
    assert not (tmp_path / "r").exists()


def test_map_goes_on_over_frames_without_depth(capsys, exact_world, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(exact_world / "trajectory_1", scene)
    shutil.copy(exact_world / "instance_id_map.txt", tmp_path)
    depths = sorted((scene / "high_res_depth").glob("*.png"))
    for path in depths[10:13]:  # a gap of three frames with no depth at all
        cv2.imwrite(str(path), np.zeros_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    code, stdout, _ = run(capsys, "map", scene, "--out", tmp_path / "r")
    assert code == 0, stdout
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())["mapping"]
    assert m["lost_frames"] >= 3
    assert m["ate_rmse_m"] < 0.1
