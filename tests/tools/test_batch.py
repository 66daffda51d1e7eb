"""``ssod batch``: two tiny homes on a local Ray instance and one after another without Ray, each
home's run folder byte-identical to a separate ``ssod run`` of it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.tools.conftest import run_files
from tools import batch
from tools.batch import SUMMARY_JSON, SUMMARY_MD, mean_figures, read_manifest, tasks_of
from tools.config import SsodConfig


def _differing(got: Path, want: Path, want_written_in: Path) -> list[str]:
    mine, theirs = run_files(got, got), run_files(want, want_written_in)
    assert sorted(mine) == sorted(theirs)
    return [name for name in theirs if mine[name] != theirs[name]]


@pytest.fixture(scope="module")
def homes(first_run, perception_world, tmp_path_factory):
    """(manifest, the references by home: (folder, the folder it was written in)): home "run"
    is the first run's two scans, home "b" the second scan alone, run separately here (each
    home named as its reference's folder: the report's title names it)."""
    from tools import cli

    root, cfg, _, _ = first_run
    here = tmp_path_factory.mktemp("batch")
    manifest = here / "homes.yaml"
    manifest.write_text(yaml.safe_dump({"homes": [
        {"name": "run", "train": str(perception_world / "grid_1"),
         "test": str(perception_world / "grid_2"), "poses": "gt"},
        {"name": "b", "train": str(perception_world / "grid_2"), "poses": "gt"},
    ]}))  # fmt: skip
    alone = here / "b"
    with pytest.raises(SystemExit) as exited:
        cli.main(["-c", str(cfg), "run", str(perception_world / "grid_2"), "--out", str(alone),
                  "--poses", "gt"])  # fmt: skip
    assert exited.value.code == 0
    return manifest, cfg, {"run": (root / "reference", root / "run"), "b": (alone, alone)}


def test_a_home_is_four_tasks_and_a_home_without_a_test_scan_three(homes):
    manifest, _, _ = homes
    a, b = read_manifest(manifest, Path("out"), SsodConfig())
    assert a.config.mapping.poses == "gt" and a.out == Path("out/run")
    groups = {t.group: t for t in tasks_of(a)}
    assert list(groups) == ["scan", "test scan", "training", "rest"]
    assert groups["training"].after == ("scan",) and groups["training"].gpu
    assert groups["rest"].after == ("training", "test scan")
    assert "embed_test" in groups["rest"].stages and groups["rest"].stages[-1] == "report"
    assert [t.group for t in tasks_of(b)] == ["scan", "training", "rest"]


@pytest.mark.skipif(not batch.ray_available(), reason="Ray is not installed (ssod[ray])")
def test_a_batch_on_ray_gives_each_home_the_files_of_its_own_run(ssod, homes, tmp_path):
    manifest, cfg, references = homes
    code, stdout, err = ssod("-c", cfg, "batch", manifest, "--out", tmp_path)
    assert code == 0, err
    summary = json.loads((tmp_path / SUMMARY_JSON).read_text())
    assert summary["executor"] == "Ray, a local instance" and summary["resources"]["CPU"] >= 1
    assert [h["status"] for h in summary["homes"]] == ["done", "done"]
    for name, (want, written_in) in references.items():
        assert _differing(tmp_path / name, want, written_in) == [], name
    a, b = (h["headline"] for h in summary["homes"])
    mean = (a["association precision"] + b["association precision"]) / 2
    assert summary["mean"]["association precision"] == pytest.approx(mean)
    table = (tmp_path / SUMMARY_MD).read_text()
    assert "| figure | run | b | mean |" in table and "| train |" in table
    assert "Ray, a local instance" in stdout


def test_without_ray_the_homes_run_one_after_another_and_a_rerun_resumes(
    ssod, homes, tmp_path, monkeypatch
):
    manifest, cfg, references = homes
    only_b = tmp_path / "b.yaml"
    entries = yaml.safe_load(manifest.read_text())["homes"]
    only_b.write_text(yaml.safe_dump({"homes": [e for e in entries if e["name"] == "b"]}))
    monkeypatch.setattr(batch, "ray_available", lambda: False)
    code, _, err = ssod("-c", cfg, "batch", only_b, "--out", tmp_path / "out")
    assert code == 0, err
    assert "warning: Ray is not installed" in err
    want, written_in = references["b"]
    assert _differing(tmp_path / "out" / "b", want, written_in) == []
    code, _, _ = ssod("-c", cfg, "batch", only_b, "--out", tmp_path / "out")
    summary = json.loads((tmp_path / "out" / SUMMARY_JSON).read_text())
    statuses = {s for t in summary["homes"][0]["tasks"] for _, s, _ in t["stages"]}
    assert code == 0 and statuses == {"up to date"}
    assert summary["executor"].startswith("one after another")


def test_a_failed_task_fails_its_home_with_its_error_and_what_waits_on_it_runs_not(
    ssod, homes, tmp_path, monkeypatch
):
    manifest, cfg, _ = homes
    failing = tmp_path / "homes.yaml"
    entries = yaml.safe_load(manifest.read_text())["homes"]
    failing.write_text(yaml.safe_dump({"homes": [{**entries[1], "name": "broken"}]}))
    monkeypatch.setattr(batch, "ray_available", lambda: False)
    ran = []

    def run_group(home, stages, *after):
        ran.append(stages)
        raise RuntimeError("the disk went away")

    monkeypatch.setattr(batch, "run_group", run_group)
    code, _, err = ssod("-c", cfg, "batch", failing, "--out", tmp_path / "out")
    assert code == 1 and len(ran) == 1  # the scan's task; training and the rest never start
    assert "broken: internal error: RuntimeError: the disk went away" in err
    summary = json.loads((tmp_path / "out" / SUMMARY_JSON).read_text())
    assert summary["homes"][0]["status"] == "failed"
    assert [t["status"] for t in summary["homes"][0]["tasks"]] == ["failed"] * 3
    assert "## Failed" in (tmp_path / "out" / SUMMARY_MD).read_text()


def test_the_mean_skips_what_is_not_a_number():
    rows = [{"headline": {"x": 1.0, "y": "2 / 3", "z": True}}, {"headline": {"x": 3}}]
    assert mean_figures(rows) == {"x": 2.0}
