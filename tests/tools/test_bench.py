"""``bench/RESULTS.md``: the results file's figures as tables by stage, targets judged."""

from __future__ import annotations

from tools.bench import results_markdown


def test_results_markdown_lays_out_each_stage_with_its_targets():
    results = {
        "machine": {"python": "3.11"},
        "worlds": [
            {"seed": 9001, "map_ate_pct_path": 0.5, "discovery_precision.grid": 0.97,
             "ssod_dist_map50_k1.grid": 0.2, "discovery_sweep.grid": [[0.3, 1.0, 0.5]]},
            {"seed": 9002, "map_ate_pct_path": 1.5, "discovery_precision.grid": 0.99,
             "ssod_dist_map50_k1.grid": None},
            {"seed": "all", "meanshift_20k_seconds": 30.0},
        ],
    }  # fmt: skip
    text = results_markdown(results)
    assert "not the paper's numbers" in text
    assert "| figure | world 9001 | world 9002 | all worlds | target | met |" in text
    assert "| `map_ate_pct_path` | 0.500 | 1.500 | - | <= 1.0 | **no** |" in text
    assert "| `discovery_precision.grid` | 0.970 | 0.990 | - | >= 0.95 | yes |" in text
    assert "| `ssod_dist_map50_k1.grid` | 0.200 | - | - | >= 0.25 | **no** |" in text
    assert "| `meanshift_20k_seconds` | - | - | 30.000 | <= 60.0 | yes |" in text
    assert "discovery_sweep" not in text  # curves stay in results.json
    order = [text.index(h) for h in ("## Mapping", "## Discovery", "## Few-shot", "## Rendering")]
    assert order == sorted(order)
