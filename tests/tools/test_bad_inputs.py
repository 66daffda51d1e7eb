"""The bad-input catalogue (README, "Bad input"): each row a broken input given to `ssod`, the
one line it answers with, exit code 2, the input untouched and nothing half-written."""

from __future__ import annotations

import errno
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mapping.imageio import write_png
from tests.mapping.builders import (
    avd_entry,
    avd_name,
    pose,
    tum_pose_line,
    write_avd,
    write_image_structs,
    write_lines,
    write_tum,
)
from tools.headline import HEADLINE_END, HEADLINE_START, TARGETS_START


@dataclass(frozen=True)
class Row:
    """``build(tmp)`` makes the input under ``tmp/in`` and returns the command's arguments;
    the error line must name ``names`` (a path under ``tmp/under``) and contain ``says``. With
    ``disk_full_after``, the device is full after that many files were written whole."""

    input: str
    build: Callable[[Path], list]
    names: str
    says: str
    under: str = "in"
    disk_full_after: int | None = None


def _tum(tmp: Path, **kw) -> Path:
    return write_tum(tmp / "in", **kw)


def _tum_then(change: Callable[[Path], None], **kw) -> Callable[[Path], list]:
    def build(tmp: Path) -> list:
        folder = _tum(tmp, **kw)
        change(folder)
        return ["info", folder]

    return build


def _avd_then(change: Callable[[Path], None], **kw) -> Callable[[Path], list]:
    def build(tmp: Path) -> list:
        folder = write_avd(tmp / "in", **kw)
        change(folder)
        return ["info", folder]

    return build


def _lines(name: str, *lines: str) -> Callable[[Path], None]:
    return lambda folder: write_lines(folder / name, list(lines))


def _truncate(name: str) -> Callable[[Path], None]:
    def change(folder: Path) -> None:
        path = next(iter(sorted(folder.glob(name))))
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])

    return change


def _config(text: str, *args: str) -> Callable[[Path], list]:
    def build(tmp: Path) -> list:
        (tmp / "in").mkdir()
        (tmp / "in" / "my.yaml").write_text(text)
        return ["-c", tmp / "in" / "my.yaml", "config", *args]

    return build


def _manifest(text: str) -> Callable[[Path], list]:
    def build(tmp: Path) -> list:
        write_tum(tmp / "in" / "scan")
        (tmp / "in" / "homes.yaml").write_text(text)
        return ["batch", tmp / "in" / "homes.yaml", "--out", tmp / "out"]

    return build


def _run_of(tmp: Path) -> list:
    from tools.runs import start_run

    first = write_tum(tmp / "in" / "first")
    start_run(tmp / "in" / "run", first)
    return ["propose", tmp / "in" / "run"]


def _headline(results: str, readme: str) -> Callable[[Path], list]:
    def build(tmp: Path) -> list:
        (tmp / "in").mkdir(parents=True)
        (tmp / "in" / "results.json").write_text(results)
        (tmp / "in" / "README.md").write_text(readme)
        return ["bench", "--from-results", "--out", tmp / "in" / "results.json",
                "--readme", tmp / "in" / "README.md"]  # fmt: skip

    return build


RESULTS = '{"worlds": [{"seed": 9001, "association_gt_precision": 0.9}, {"seed": "all"}]}'
MARKED = f"# r\n{HEADLINE_START}\n{HEADLINE_END}\n"
GT = [(0.1 * k, pose(0.1 * k, (0.05 * k, 0, 0))) for k in range(4)]
RIGID = [(f"{avd_name(k)}.jpg", np.eye(3), np.zeros(3)) for k in range(3)]

CATALOGUE = [
    Row("a folder that does not exist", lambda t: ["info", t / "in" / "none"], "none",
        "does not exist"),
    Row("a TUM folder without depth.txt", _tum_then(lambda f: (f / "depth.txt").unlink()),
        "", "depth.txt"),
    Row("rgb.txt: a timestamp that is not a number",
        _tum_then(_lines("rgb.txt", "0.0 rgb/0.000000.png", "zero rgb/0.100000.png")),
        "rgb.txt", "timestamp"),
    Row("rgb.txt: a listed frame missing on disk",
        _tum_then(lambda f: (f / "rgb" / "0.100000.png").unlink()), "rgb.txt", "does not exist"),
    Row("rgb.txt: timestamps out of order",
        _tum_then(_lines("rgb.txt", "0.1 rgb/0.100000.png", "0.0 rgb/0.000000.png")),
        "rgb.txt", "lists are in time order"),
    Row("rgb.txt: a line without a path", _tum_then(_lines("rgb.txt", "0.0")), "rgb.txt",
        "expected 'timestamp path'"),
    Row("rgb and depth frames that never pair in time",
        lambda t: ["info", _tum(t, depth_times=(5.0, 5.1, 5.2, 5.3))], "", "pair"),
    Row("groundtruth.txt: a duplicated timestamp",
        _tum_then(_lines("groundtruth.txt", tum_pose_line(0.0, np.eye(4)),
                         tum_pose_line(0.0, np.eye(4))), groundtruth=GT),
        "groundtruth.txt", "duplicate timestamp"),
    Row("groundtruth.txt: a pose that is not rigid (quaternion norm 2)",
        _tum_then(_lines("groundtruth.txt", "0.0 0 0 0 0 0 0 2")), "groundtruth.txt",
        "not a rotation"),
    Row("groundtruth.txt: a line with 7 fields",
        _tum_then(_lines("groundtruth.txt", "0.0 0 0 0 0 0 1")), "groundtruth.txt",
        "expected 8 fields"),
    Row("a truncated PNG frame", _tum_then(_truncate("depth/*.png")), "depth", "truncated"),
    Row("a depth image that is 8-bit, not 16-bit",
        _tum_then(lambda f: write_png(f / "depth" / "0.000000.png",
                                      np.zeros((24, 32), np.uint8))),
        "depth", "16-bit"),
    Row("a text file where an image should be",
        _tum_then(lambda f: (f / "rgb" / "0.000000.png").write_text("not an image")),
        "rgb", "image"),
    Row("intrinsics.yaml: an unknown key",
        _tum_then(lambda f: (f / "intrinsics.yaml").write_text("fx: 1\nfy: 1\ncx: 1\ncy: 1\n"
                                                               "focal: 3\n")),
        "intrinsics.yaml", "unknown keys"),
    Row("intrinsics.yaml: not valid YAML",
        _tum_then(lambda f: (f / "intrinsics.yaml").write_text("fx: [1\n")), "intrinsics.yaml",
        "invalid YAML"),
    Row("intrinsics inconsistent with the images (principal point outside)",
        _tum_then(lambda f: (f / "intrinsics.yaml").write_text(
            "fx: 30\nfy: 30\ncx: 500\ncy: 12\nwidth: 32\nheight: 24\n")),
        "intrinsics.yaml", "principal point (500, 12) lies outside the 32x24 image"),
    Row("intrinsics flags whose principal point is outside the images",
        lambda t: ["info", _tum(t), "--cx", "-40"], "", "lies outside the 32x24 image"),
    Row("depth in millimetres read as metres (depth_factor 1)",
        lambda t: ["info", _tum(t, depth_value=2000, intrinsics={"fx": 30, "fy": 30, "cx": 16,
                                                                 "cy": 12, "depth_factor": 1})],
        "depth", "is 2e+03 m at depth_factor 1; it looks like millimetres (depth_factor 1000)"),
    Row("depth in metres read at TUM's 1/5000 m", lambda t: ["info", _tum(t, depth_value=2)],
        "depth", "it looks like metres (depth_factor 1)"),
    Row("a run folder of another sequence",
        lambda t: [*_run_of(t), "--sequence", _tum(t, rgb_times=(1.0, 1.1, 1.2))],
        "run", "already a run folder of"),
    Row("cameras.txt missing from an AVD scene",
        _avd_then(lambda f: (f / "cameras.txt").unlink()), "cameras.txt", "does not exist"),
    Row("cameras.txt: width that is not an integer",
        _avd_then(lambda f: None, camera_line="1 PINHOLE wide 24 30 30 16 12"), "cameras.txt",
        "integers"),
    Row("image_structs.mat that is not a MATLAB file",
        _avd_then(lambda f: (f / "image_structs.mat").write_text("hello")),
        "image_structs.mat", "MATLAB"),
    Row("image_structs.mat: a rotation that is a reflection (not rigid)",
        _avd_then(lambda f: write_image_structs(
            f / "image_structs.mat",
            [(f"{avd_name(k)}.jpg", np.diag([1.0, 1.0, -1.0]), np.zeros(3)) for k in range(3)],
            1.0)),
        "image_structs.mat", "not a rigid pose"),
    Row("annotations.json that is not valid JSON",
        _avd_then(lambda f: (f / "annotations.json").write_text("{\"a\": ")), "annotations.json",
        "JSON"),
    Row("annotations naming an unknown instance",
        _avd_then(lambda f: None, instance_map="cup 1\n",
                  annotations={f"{avd_name(0)}.jpg": avd_entry([(1, 1, 9, 9, 7, 0)])}),
        "annotations.json", "7"),
    Row("annotations naming an image that is not there",
        _avd_then(lambda f: None, annotations={"000999999999901.jpg": avd_entry()}),
        "annotations.json", "000999999999901"),
    Row("an AVD depth image missing",
        _avd_then(lambda f: (f / "high_res_depth" / f"{avd_name(1)[:13]}03.png").unlink()),
        "high_res_depth", "does not exist"),
    Row("a truncated JPEG frame", _avd_then(_truncate("jpg_rgb/*.jpg")), "jpg_rgb",
        "truncated"),
    Row("config: an unknown key", _config("mapping:\n  odometry:\n    widht: 3\n"), "my.yaml",
        "widht"),
    Row("config: a value out of range, with the range",
        _config("perception:\n  embedding:\n    steps: -3\n"), "my.yaml", "greater than"),
    Row("config: not valid YAML", _config("mapping: [\n"), "my.yaml", "not valid YAML"),
    Row("config: a list where a section should be", _config("- 1\n- 2\n"), "my.yaml",
        "mapping of sections"),
    Row("a disk that fills up mid-run (after 2 files)",
        lambda t: ["map", _tum(t, groundtruth=GT), "--out", t / "out", "--poses", "gt"], "",
        "no space left on the device", under="out", disk_full_after=2),
    Row("batch manifest: an unknown key",
        _manifest("homes:\n  - {name: a, train: scan, scan2: scan}\n"), "homes.yaml",
        "homes.0.scan2: Extra inputs are not permitted"),
    Row("batch manifest: a home name given twice",
        _manifest("homes:\n  - {name: a, train: scan}\n  - {name: a, train: scan}\n"),
        "homes.yaml", "home name 'a' is given twice"),
    Row("batch manifest: a home's scan that does not exist",
        _manifest("homes:\n  - {name: a, train: scan, test: none}\n"), "none",
        "does not exist"),
    Row("bench results that are not ssod bench's", _headline("[1, 2]", MARKED), "results.json",
        "not a results file of ssod bench"),
    Row("bench results with a world that has no seed", _headline('{"worlds": [{}]}', MARKED),
        "results.json", "a world without its seed"),
    Row("bench results whose summary is not a table of targets",
        _headline('{"worlds": [{"seed": 1}], "summary": {"map_fps": 3}}', MARKED),
        "results.json", "a summary that is not a table of targets"),
    Row("a README without the headline table's markers (checked before a bench run starts)",
        _headline(RESULTS, "# r\n"),
        "README.md", "no headline table's markers"),
    Row("a README with the targets table's start marker and no end",
        _headline(RESULTS, MARKED + TARGETS_START + "\n"),
        "README.md", "no targets table's markers"),
]  # fmt: skip


def _tree(folder: Path) -> dict[str, str]:
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


@pytest.mark.parametrize("row", CATALOGUE, ids=[r.input for r in CATALOGUE])
def test_bad_input_is_one_line_exit_2_and_nothing_changed(ssod, tmp_path, row, monkeypatch):
    args = row.build(tmp_path)
    before = _tree(tmp_path / "in")
    if row.disk_full_after is not None:
        monkeypatch.setattr(os, "fsync", _fills_up_after(row.disk_full_after))
    code, out, err = ssod(*args)
    lines = err.strip().splitlines()
    if row.disk_full_after is not None:
        lines = [line for line in lines if "━" not in line]  # the progress bar of the stage
    assert code == 2, (code, out, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert str(tmp_path / row.under / row.names) in lines[0] and row.says in lines[0], lines[0]
    assert _tree(tmp_path / "in") == before  # the input is only ever read
    if row.disk_full_after is None:
        assert {p.name for p in tmp_path.iterdir()} <= {"in"}  # nothing written beside it
        return
    written = [p for p in (tmp_path / "out").rglob("*") if p.is_file()]
    assert len(written) == row.disk_full_after  # whole files only, no temporary one left
    for path in written:
        if path.suffix == ".json":
            json.loads(path.read_text())


def _fills_up_after(files: int) -> Callable[[int], None]:
    """``os.fsync`` on a device that is full once ``files`` files were synced."""
    synced = []
    real = os.fsync

    def fsync(fd: int) -> None:
        if len(synced) >= files:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        synced.append(fd)
        real(fd)

    return fsync


def test_the_readme_catalogue_lists_every_row():
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    lines = readme[readme.index("## Bad input") :].splitlines()
    start = next(n for n, line in enumerate(lines) if line.startswith("| input |")) + 2
    rows = []
    for line in lines[start:]:
        if not line.startswith("| "):
            break
        rows.append(line.split(" | ")[0].removeprefix("| "))
    assert rows == [r.input for r in CATALOGUE]
    assert len(rows) >= 25  # the issue asks for at least 25
