"""``ssod bench``: a house through the pipeline and the figures it adds, RESULTS.md's tables."""

from __future__ import annotations

import dataclasses
import json

import pytest

from tools import bench
from tools.bench import paper_sweep, results_markdown


def test_results_markdown_lays_out_each_stage_with_its_targets():
    results = {
        "form": "full",
        "machine": {"python": "3.11"},
        "worlds": [
            {"seed": 9001, "map_ate_pct_path": 0.5, "discovery_precision": 0.97,
             "ssod_dist_map50_k1": 0.2, "discovery_sweep": [[0.3, 1.0, 0.5]],
             "world_reused": True},
            {"seed": 9002, "map_ate_pct_path": 1.5, "discovery_precision": 0.99,
             "ssod_dist_map50_k1": None, "world_reused": False},
            {"seed": "all", "meanshift_20k_seconds": 30.0, "suite_minutes": 44.0},
        ],
    }  # fmt: skip
    text = results_markdown(results)
    assert "not the paper's numbers" in text and "Form: full" in text
    assert "| figure | house 9001 | house 9002 | mean | target | met |" in text
    assert "| `map_ate_pct_path` | 0.500 | 1.500 | 1.000 | <= 1 | **no** |" in text
    assert "| `discovery_precision` | 0.970 | 0.990 | 0.980 | >= 0.95 | yes |" in text
    assert "| `ssod_dist_map50_k1` | 0.200 | - | 0.200 | >= 0.25 | **no** |" in text
    assert "| `world_reused` | True | False | - |  |  |" in text  # flags are not averaged
    assert "| `meanshift_20k_seconds` | 30.000 | <= 60 | yes |" in text
    assert "| `suite_minutes` | 44.000 | <= 45 | yes |" in text
    assert "discovery_sweep" not in text  # curves stay in results.json
    order = [text.index(h) for h in ("## Mapping", "## Discovery", "## Few-shot", "## The suite")]
    assert order == sorted(order)


def test_the_sweep_from_the_lowest_threshold_equals_the_rule_run_at_each(scans):
    # The paper's matching is greedy, highest IoU first: its pairs above a threshold are the
    # lowest threshold's pairs above it, so one association gives the whole sweep.
    from perception.association import AssociationRule
    from perception.table import PROPOSALS, ProposalTable
    from tools import perception_stage as stage
    from tools.config import SsodConfig
    from tools.runs import run_sequence

    config = SsodConfig()
    seq = run_sequence(scans / "g1", config)
    table = ProposalTable.read(scans / "g1" / PROPOSALS, len(seq))
    views = stage.depth_views(seq, [seq.pose(i) for i in range(len(seq))], 160)
    paper = AssociationRule.paper()
    lowest = stage.associate_views(views, table, config.perception, paper)
    sweep = paper_sweep(lowest, table, (0.1, 0.3, 0.5))
    assert len(lowest.pairs) > 0 and sweep[0][2] > 0
    for threshold, precision, recall in sweep:
        rule = dataclasses.replace(paper, min_iou=threshold)
        direct = stage.associate_views(views, table, config.perception, rule).scores
        assert (precision, recall) == (direct["precision"], direct["recall"]), threshold


QUICK_HOUSE = {
    "synth": {"rooms_min": 1, "rooms_max": 1, "instances": 8,
              "camera": {"width": 320, "height": 240, "fx": 262.5, "fy": 262.5},
              "grid": {"frames": 24, "headings": 12, "spacing_min_m": 0.3,
                       "spacing_max_m": 0.5}},
    "mapping": {"poses": "gt"},  # the bench's plumbing is under test, not pose estimation
    "perception": {"embedding": {"steps": 6, "checkpoint_every": 3, "min_crops": 8,
                                 "frames_per_step": 4, "crop_px": 32, "width": 8}},
    "discovery": {"min_members": 2, "sweep": [0.02], "tsne_points": 0, "bandwidth": 0.02},
    "fewshot": {"shots": [1], "draws": 1, "untrained_shots": [1], "supervised_shots": [1],
                "supervised_steps": 3, "supervised_batch": 8},
    "objects": {"min_points": 4, "max_extent_m": 10.0},
}  # fmt: skip


@pytest.fixture(scope="module")
def quick_bench(tmp_path_factory):
    from tools.config import validated

    folder = tmp_path_factory.mktemp("bench")
    out, full = folder / "quick" / "results.json", folder / "results.json"
    config = validated(
        QUICK_HOUSE
        | {"bench": {"seeds": [3, 4], "quick_frames": 24, "out": str(full), "quick_out": str(out)}}
    )
    with pytest.MonkeyPatch.context() as mp:
        original = bench.meanshift_seconds
        mp.setattr(bench, "meanshift_seconds", lambda: original(count=400))
        results = bench.run_bench(config, quick=True)
    return out, results


def test_the_quick_form_runs_the_first_house_through_the_pipeline(quick_bench):
    from tools.runs import read_metrics

    out, results = quick_bench
    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    assert sorted(p.name for p in out.parent.parent.iterdir()) == ["quick"]  # the full's kept
    (house, suite) = results["worlds"]
    assert house["seed"] == 3 and house["frames"] == 24 and suite["seed"] == "all"
    assert "suite_minutes_quick" in suite and "suite_minutes" not in suite
    assert "map_ate_pct_path" not in house  # tours are the full form's
    run = out.parent / "houses" / "3" / "run"
    train, test = read_metrics(run), read_metrics(run / "test")
    assert (
        house["association_gt_precision"]
        == train["association"]["per_pose_source"]["gt"]["precision"]
    )
    assert house["ssod_dist_map50_k1"] == test["ssod_dist"]["map50"]["k1"]
    assert house["discovery_recall"] == train["discovery"]["recall"]
    assert set(bench.RUN_FIGURES) <= set(house)
    assert [t for t, _, _ in house["association_paper_sweep"]] == list(bench.PAPER_SWEEP)
    assert house["objects_count_gt"] >= 0 and house["stage_seconds_fewshot"] > 0
    assert house["proposals_fps_alone"] > 0 and "proposals_fps_alone" in bench.TARGETS
    assert (out.parent / "houses" / "3" / "run_gtposes" / "objects.json").is_file()
    summary = results["summary"]
    assert "map_ate_pct_path" not in summary and summary["suite_minutes_quick"]["met"] is True
    text = (out.parent / "RESULTS.md").read_text()
    assert "| figure | house 3 | target | met |" in text and "Form: quick" in text


def test_a_world_is_reused_while_its_config_is_unchanged(quick_bench):
    from tools.config import validated

    out, results = quick_bench
    assert results["worlds"][0]["world_reused"] is False
    config = validated(QUICK_HOUSE)
    folder = out.parent / "houses" / "3" / "world"
    stamp = (folder / "world.json").stat().st_mtime_ns
    row, _ = bench.house_world(folder, bench.house_synth(config, 3, 24, ["grid"]), None)
    assert row["world_reused"] and "world_seconds" not in row
    assert (folder / "world.json").stat().st_mtime_ns == stamp


def test_reading_peaks_grow_only_for_a_reader_that_keeps_its_frames(tiny_world, monkeypatch):
    from mapping.sequence import Sequence
    from tools.bench import read_fps

    scene = tiny_world / "trajectory_1"
    fps, ahead, half, full = read_fps(scene, "auto")
    assert fps > 0 and ahead > 0
    assert full == pytest.approx(half, rel=0.02)  # one frame's arrays at a time, every frame

    kept, frame = [], Sequence.frame
    monkeypatch.setattr(Sequence, "frame", lambda self, i: kept.append(frame(self, i)) or kept[-1])
    _, _, half, full = read_fps(scene, "auto")
    assert full > 1.6 * half  # 30 frames held against 15


def test_the_headline_table_shows_each_house_the_mean_and_the_target():
    from tools.headline import headline_table

    results = {
        "worlds": [
            {"seed": 1, "association_gt_precision": 0.9, "grid_lost_frames": 1,
             "grid_lost_frames_scan2": 2},
            {"seed": 2, "association_gt_precision": 0.96, "grid_lost_frames": 4,
             "grid_lost_frames_scan2": None},
            {"seed": "all", "suite_minutes": 30.0},
        ]
    }  # fmt: skip
    lines = headline_table(results).splitlines()
    assert lines[0] == "| figure | house 1 | house 2 | mean | target |"
    assert "| association, GT poses: precision | 0.900 | 0.960 | 0.930 | ≥ 0.95 |" in lines
    lost = "| grid scan frames without a pose (scan 1; scan 2) | 1 / 2 | 4 / - | 2.5 / 2.0 |  |"
    assert lost in lines
    assert len(lines) == 4  # rows no house has a figure for are left out
    results["worlds"][0]["association_gt_precision"] = "n/a"  # not a number: not shown
    assert "| association, GT poses: precision | - | 0.960 | 0.960 | ≥ 0.95 |" in (
        headline_table(results).splitlines()
    )


def test_with_headline_replaces_only_the_marked_table(tmp_path):
    from mapping.errors import InputError
    from tools.headline import HEADLINE_END, HEADLINE_START, with_headline

    readme = tmp_path / "README.md"
    readme.write_text(f"# a\n\n{HEADLINE_START}\n| old |\n{HEADLINE_END}\n\nafter\n")
    assert with_headline(readme, "| new |") == (
        f"# a\n\n{HEADLINE_START}\n| new |\n{HEADLINE_END}\n\nafter\n"
    )
    readme.write_text(f"`{HEADLINE_START}` quoted in a sentence\n{HEADLINE_END}\n")
    with pytest.raises(InputError, match="no headline table's markers"):
        with_headline(readme, "| new |")


def test_the_targets_table_shows_the_worst_house_the_mean_and_the_verdict():
    from tools.headline import targets_table

    results = {
        "summary": {
            "association_gt_precision": {"worst": 0.9, "mean": 0.93, "met": False},
            "map_fps": {"worst": 12.34, "mean": 12.34, "met": True},
            "proposals_per_frame_max": {"worst": 53, "mean": 37.0, "met": True},
            "suite_minutes_quick": {"worst": None, "mean": float("nan"), "met": None},
        }
    }
    lines = targets_table(results).splitlines()
    assert lines[0] == "| figure | worst house | mean | target | met |"
    assert lines[2:] == [  # in TARGETS' order, the headline table's labels where it has them
        "| tour mapping stage, frames/s | 12.3 | 12.3 | ≥ 10 | yes |",
        "| proposals in a frame, most | 53 | 37.0 | ≤ 100 | yes |",
        "| association, GT poses: precision | 0.900 | 0.930 | ≥ 0.95 | **no** |",
        "| the quick suite, minutes | - | - | ≤ 10 | - |",
    ]
    assert targets_table({"worlds": []}).count("\n") == 1  # no summary: the head alone


def test_with_bench_tables_writes_the_targets_table_only_where_it_is_marked(tmp_path):
    from mapping.errors import InputError
    from tools.headline import (
        HEADLINE_END,
        HEADLINE_START,
        TARGETS_END,
        TARGETS_START,
        with_bench_tables,
    )

    results = {
        "worlds": [{"seed": 1, "discovery_recall": 0.8}],
        "summary": {"discovery_recall": {"worst": 0.8, "mean": 0.8, "met": True}},
    }
    readme = tmp_path / "README.md"
    headline = f"{HEADLINE_START}\n| old |\n{HEADLINE_END}\n"
    readme.write_text(headline)
    text = with_bench_tables(readme, results)
    assert "| discovery recall (same) | 0.80 | ≥ 0.75 |" in text and "worst house" not in text
    readme.write_text(f"{headline}\nmet:\n{TARGETS_START}\n| old |\n{TARGETS_END}\nend\n")
    text = with_bench_tables(readme, results)
    assert "| old |" not in text and text.endswith(
        f"met:\n{TARGETS_START}\n| figure | worst house | mean | target | met |\n"
        f"| --- | --- | --- | --- | --- |\n| discovery recall (same) | 0.800 | 0.800 | ≥ 0.75 |"
        f" yes |\n{TARGETS_END}\nend\n"
    )
    readme.write_text(f"{headline}{TARGETS_END}\n")  # an end marker alone
    with pytest.raises(InputError, match="no targets table's markers"):
        with_bench_tables(readme, results)


def test_the_readme_tables_are_the_bench_results_file():
    """The README's headline and targets tables are ``ssod bench --readme``'s output for
    ``bench/results.json``: a bench run whose README was not regenerated fails here."""
    from pathlib import Path

    from tools.headline import TARGETS_START, with_bench_tables

    root = Path(__file__).parents[2]
    results = json.loads((root / "bench" / "results.json").read_text())
    readme = root / "README.md"
    assert TARGETS_START in readme.read_text()
    assert with_bench_tables(readme, results) == readme.read_text(), (
        "run `ssod bench --from-results --readme README.md`"
    )


def test_ssod_bench_from_results_writes_the_table_and_runs_nothing(ssod, tmp_path):
    from tools.headline import HEADLINE_END, HEADLINE_START

    results = tmp_path / "results.json"
    results.write_text(json.dumps({"worlds": [{"seed": 7, "discovery_recall": 0.8}]}))
    readme = tmp_path / "README.md"
    readme.write_text(f"{HEADLINE_START}\n{HEADLINE_END}\n")
    code, out, err = ssod("bench", "--from-results", "--out", results, "--readme", readme)
    assert code == 0, err
    assert "| discovery recall (same) | 0.80 | ≥ 0.75 |" in readme.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md", "results.json"]


def test_ssod_bench_quick_reads_and_writes_apart_from_the_full_suite(ssod, tmp_path, monkeypatch):
    from pathlib import Path

    from tools.headline import HEADLINE_END, HEADLINE_START

    written = []

    def suite(config, quick, progress):
        written.append((bench.results_path(config, quick), quick))
        return {"worlds": [{"seed": "all", "suite_minutes_quick": 1.0}], "summary": {}}

    monkeypatch.setattr(bench, "run_bench", suite)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.yaml").write_text("bench: {out: elsewhere/x.json}\n")  # quick/ beside it
    code, _, err = ssod("bench", "--quick")
    assert code == 0, err
    assert written == [(Path("bench/quick/results.json"), True)]
    (tmp_path / "bench" / "quick").mkdir(parents=True)
    (tmp_path / "bench" / "quick" / "results.json").write_text(
        json.dumps({"worlds": [{"seed": 7, "discovery_recall": 0.5}]})
    )
    (tmp_path / "bench" / "results.json").write_text(
        json.dumps({"worlds": [{"seed": 7, "discovery_recall": 0.9}]})
    )
    readme = tmp_path / "README.md"
    readme.write_text(f"{HEADLINE_START}\n{HEADLINE_END}\n")
    code, _, err = ssod("bench", "--from-results", "--readme", readme)
    assert code == 0, err
    assert "| discovery recall (same) | 0.90 | ≥ 0.75 |" in readme.read_text()
    for refused, hint in ((["--frames", "5"], "--frames"), (["--quick"], "full suite")):
        code, _, err = ssod("bench", "--from-results", *refused, "--readme", readme)
        assert code == 2 and hint in err, err
    code, _, err = ssod("bench", "--quick", "--out", "mine/r.json")
    assert code == 0, err
    code, _, err = ssod("-c", tmp_path / "c.yaml", "bench", "--quick")
    assert code == 0, err
    assert written[1:] == [(Path("mine/r.json"), True), (Path("elsewhere/quick/x.json"), True)]


def test_ssod_bench_refuses_a_readme_without_markers_before_it_runs(ssod, tmp_path, monkeypatch):
    from tools.headline import HEADLINE_END, HEADLINE_START, TARGETS_START

    def never(*args, **kwargs):
        raise AssertionError("the suite ran before the README was checked")

    monkeypatch.setattr(bench, "run_bench", never)
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    code, _, err = ssod("bench", "--out", tmp_path / "results.json", "--readme", readme)
    assert code == 2 and "no headline table's markers" in err
    readme.write_text(f"{HEADLINE_START}\n{HEADLINE_END}\n{TARGETS_START}\n")  # no end
    code, _, err = ssod("bench", "--out", tmp_path / "results.json", "--readme", readme)
    assert code == 2 and "no targets table's markers" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]
    code, _, err = ssod("bench", "--from-results", "--out", tmp_path / "results.json")
    assert code == 2 and "--readme" in err
