"""``ssod run``: every stage on two scans, reruns that skip what is up to date."""

from __future__ import annotations

import json

import pytest

from tools.pipeline import STAGES_JSON, stage_names

QUICK = (
    "perception:\n"
    "  embedding: {steps: 6, checkpoint_every: 3, min_crops: 8, frames_per_step: 4,"
    " crop_px: 32, width: 8}\n"
    "discovery: {min_members: 2, sweep: [0.02], tsne_points: 0, bandwidth: 0.02}\n"
    "fewshot: {shots: [1], draws: 1, untrained_shots: [1], supervised_steps: 3,"
    " supervised_batch: 8}\n"
    "objects: {min_points: 4, max_extent_m: 10.0}\n"
)


@pytest.fixture(scope="module")
def first_run(perception_world, tmp_path_factory):
    from tools import cli

    root = tmp_path_factory.mktemp("pipeline")
    cfg = root / "quick.yaml"
    cfg.write_text(QUICK)
    run = root / "run"
    args = ["-c", cfg, "run", perception_world / "grid_1", "--test", perception_world / "grid_2",
            "--out", run, "--poses", "gt"]  # fmt: skip
    with pytest.raises(SystemExit) as exited:
        cli.main([str(a) for a in args])
    assert exited.value.code == 0
    return root, cfg, run, args


def _statuses(stdout: str) -> dict[str, str]:
    found = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("│┃|").split("│")]
        if len(cells) >= 2 and cells[0] in stage_names():
            found[cells[0]] = cells[1]
    return found


def test_a_run_makes_every_stage_output(first_run):
    _, _, run, _ = first_run
    record = json.loads((run / STAGES_JSON).read_text())
    assert list(record["stages"]) == stage_names() and record["started"] == {}
    for path in ("trajectory.tum", "proposals.csv", "pairs.csv", "embedder.pt", "embeddings.npy",
                 "clusters.json", "objects.json", "test/embeddings.npy", "test/clusters.json",
                 "test/fewshot/coco_gt.json", "test/objects.json", "test/moved.json"):  # fmt: skip
        assert (run / path).stat().st_size > 0, path
    test = json.loads((run / "test" / "metrics.json").read_text())
    assert "k1" in test["ssod_dist"]["map50"] and "precision" in test["moved"]


def test_a_rerun_skips_what_is_up_to_date_and_redoes_what_changed(first_run, ssod):
    root, cfg, run, args = first_run
    metrics = (run / "metrics.json").read_bytes()
    code, stdout, err = ssod(*args)
    assert code == 0, err
    assert set(_statuses(stdout).values()) == {"up to date"}
    assert "headline" in stdout and "SSOD-Dist" in stdout
    assert (run / "metrics.json").read_bytes() == metrics
    # A new bandwidth redoes discovery and what reads its clusters, nothing before it.
    changed = root / "changed.yaml"
    changed.write_text(QUICK.replace("bandwidth: 0.02", "bandwidth: 0.03"))
    code, stdout, err = ssod("-c", changed, *args[2:])
    assert code == 0, err
    ran = {name for name, status in _statuses(stdout).items() if status == "ran"}
    assert ran == {"discover", "discover_test", "fewshot", "export", "export_test", "moved"}
    # --from redoes that stage and every later one.
    code, stdout, err = ssod("-c", changed, *args[2:], "--from", "embed_test")
    ran = [name for name, status in _statuses(stdout).items() if status == "ran"]
    assert code == 0 and ran == stage_names()[stage_names().index("embed_test") :]
    code, _, err = ssod("-c", changed, *args[2:], "--from", "nonsense")
    assert code == 2 and "no stage 'nonsense'" in err


def test_a_stage_cut_off_runs_again(first_run, ssod):
    _, cfg, run, args = first_run
    assert ssod(*args)[0] == 0  # every stage up to date with this config
    record = json.loads((run / STAGES_JSON).read_text())
    del record["stages"]["export"]  # as if the process died inside it
    (run / STAGES_JSON).write_text(json.dumps(record))
    (run / "objects.json").unlink()
    code, stdout, err = ssod(*args)
    statuses = _statuses(stdout)
    assert code == 0 and statuses["export"] == "ran" and statuses["discover"] == "up to date"
    assert (run / "objects.json").is_file()
