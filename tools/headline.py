"""The README's tables of a bench run: the headline table (one row a figure, one column a house
and their mean) and the targets table (one row a target: the worst house's value, the mean,
whether it was met).

``ssod bench --readme FILE`` writes the first between ``HEADLINE_START`` and ``HEADLINE_END`` in
FILE and the second between ``TARGETS_START`` and ``TARGETS_END`` where FILE has those, so the
README's figures are the results file's, never a hand copy of them: a hand-kept list of what was
met goes stale at the next run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from mapping.errors import InputError
from tools.bench import TARGETS, house_columns, is_number, mean_of

HEADLINE_START = "<!-- ssod bench --readme: the headline table starts here -->"
HEADLINE_END = "<!-- ssod bench --readme: the headline table ends here -->"
TARGETS_START = "<!-- ssod bench --readme: the targets table starts here -->"
TARGETS_END = "<!-- ssod bench --readme: the targets table ends here -->"
_SYMBOL = {">=": "≥", ">": ">", "<=": "≤"}


@dataclass(frozen=True)
class Row:
    """One line of the table: ``keys`` the house figures shown (several joined by ``joint``),
    ``digits`` decimals of a house's value and ``mean_digits`` of the mean's (counts are whole
    in a house and fractional on average)."""

    label: str
    keys: tuple[str, ...]
    digits: int = 3
    mean_digits: int | None = None
    joint: str = " / "


def _rows() -> tuple[Row, ...]:
    def r(label, *keys, digits=3, mean_digits=None, joint=" / "):
        return Row(label, keys, digits, mean_digits, joint)

    return (
        r("grid scan ATE, % of the scanned extent (scan 1, estimated)", "grid_ate_pct_extent",
          digits=2),
        r("grid scan frames without a pose (scan 1; scan 2)", "grid_lost_frames",
          "grid_lost_frames_scan2", digits=0, mean_digits=1),
        r("proposals: recall at IoU 0.5", "proposals_recall_iou50", digits=2),
        r("association, GT poses: precision", "association_gt_precision"),
        r("association, GT poses: recall", "association_gt_recall"),
        r("association, estimated poses: F1", "association_estimated_f1"),
        r("F1 gap, GT − estimated poses", "association_f1_gap_estimated"),
        r("paper's rule (IoU > 0.1), GT poses: precision", "association_paper_gt_precision"),
        r("paper's rule (IoU > 0.1), GT poses: recall", "association_paper_gt_recall"),
        r("improved precision − paper's best at ≥ its recall",
          "association_precision_gain_vs_paper"),
        r("retrieval R@1 (scan 2 → scan 1), trained", "embedding_retrieval_r1", digits=2),
        r("retrieval R@1, untrained network", "embedding_retrieval_r1_untrained", digits=2),
        r("retrieval R@1, trained / untrained", "embedding_r1_vs_untrained", digits=2),
        r("retrieval R@1 per instance (each weighed alike), trained / untrained",
          "embedding_retrieval_r1_per_instance", "embedding_retrieval_r1_untrained_per_instance",
          digits=2),
        r("discovery precision (instances with ≥ 8 proposals)", "discovery_precision",
          digits=2),
        r("discovery recall (same)", "discovery_recall", digits=2),
        r("discovery precision, every instance (the paper's average)",
          "discovery_precision_all_instances", digits=2),
        r("discovery recall, every instance", "discovery_recall_all_instances", digits=2),
        r("discovery precision / recall, scan 2", "discovery_precision_scan2",
          "discovery_recall_scan2", digits=2),
        *(r(f"SSOD-Dist mAP@0.5 k = {k}", f"ssod_dist_map50_k{k}") for k in (1, 3, 5, 10)),
        r("SSOD-Dist, least rise from one k to the next", "ssod_dist_rises_with_k"),
        r("supervised baseline (same network, labels) k = 1", "supervised_map50_k1"),
        r("untrained nearest neighbour k = 1", "untrained_map50_k1"),
        r("untrained nearest neighbour k = 5", "untrained_map50_k5"),
        r("SSOD-Dist k = 1 / supervised k = 1", "ssod_dist_k1_vs_supervised", digits=2),
        r("SSOD-Cluster mAP@0.5 (oracle names)", "ssod_cluster_map50"),
        r("SSOD-Cluster − SSOD-Dist k = 5", "ssod_cluster_minus_dist_k5"),
        r("SSOD-Cluster labels spent", "ssod_cluster_labels_spent", digits=0, mean_digits=1),
        r("instances scored (annotated in both scans); of those discoverable (≥ 8 proposals"
          " in scan 1)", "ssod_evaluated_instances", "ssod_cluster_discoverable", digits=0,
          mean_digits=1, joint="; "),
        r("SSOD-Cluster mAP@0.5, discoverable instances", "ssod_cluster_map50_discoverable"),
        r("SSOD-Dist k = 5, discoverable instances", "ssod_dist_map50_k5_discoverable"),
        r("objects (scan 1, estimated poses)", "objects_count", digits=0, mean_digits=1),
        r("share of instances seen in ≥ 8 frames found", "objects_found_share", digits=2),
        r("object centroid error, median m, estimated poses",
          "objects_centroid_err_m_median_est"),
        r("object centroid error, median m, GT poses", "objects_centroid_err_m_median_gt"),
        r("moved: precision", "moved_precision", digits=2),
        r("moved: recall", "moved_recall", digits=2),
        r("moved: instances judged", "moved_judged", digits=0, mean_digits=1),
        r("`ssod run`, both scans, every stage: wall s", "pipeline_seconds", digits=0),
        r("proposals, frames/s (geometric, 640×480), alone", "proposals_fps_alone", digits=1),
        r("proposals, frames/s, in `ssod run` (the test scan's chain beside it)",
          "proposals_fps", digits=1),
        r("association, frame pairs/s (the run's proposals)", "association_frame_pairs_per_s",
          digits=0),
        r("association, frame pairs/s at 50 boxes a frame", "association_frame_pairs_per_s_50",
          digits=0),
        r("training steps/s (2 cores)", "embedding_steps_per_s", digits=2),
    )  # fmt: skip


ROWS = _rows()

# The targets' figures that are not a house's row of the headline table: the tour's (house
# 9001's first scan), the readers' and renderer's, and the suite's own.
_TARGET_LABELS = {
    "render_fps_1core": "rendering, frames/s on one core",
    "read_fps_avd": "reading AVD, frames/s",
    "read_fps_tum": "reading TUM, frames/s",
    "read_peak_growth": "reading's traced peak, all frames / half of them",
    "map_ate_pct_path": "tour ATE, % of the path",
    "map_vs_best_baseline": "tour ATE / the best baseline's",
    "map_odometry_fps": "tour odometry, frames/s",
    "map_tsdf_fps": "tour TSDF, frames/s",
    "map_fps": "tour mapping stage, frames/s",
    "proposals_per_frame_max": "proposals in a frame, most",
    "meanshift_20k_seconds": "mean-shift on 20,000 embeddings, s",
    "suite_minutes": "the full suite, minutes",
    "suite_minutes_quick": "the quick suite, minutes",
}


def headline_table(results: dict) -> str:
    """The table (Markdown, no trailing newline) of ``results`` (``bench/results.json``'s
    content): the houses' columns, their mean where there are several, and each row's target
    (``bench.TARGETS``, where it has one)."""
    houses, head = house_columns(results["worlds"])
    several = len(houses) > 1
    lines = ["| " + " | ".join([*head, "target"]) + " |", "|" + " --- |" * (len(head) + 1)]
    for row in ROWS:
        if not any(is_number(w.get(k)) for w in houses for k in row.keys):
            continue
        cells = [_joined(row, [w.get(k) for k in row.keys], row.digits) for w in houses]
        if several:
            means = [mean_of(w.get(k) for w in houses) for k in row.keys]
            cells.append(_joined(row, means, row.digits if row.mean_digits is None
                                 else row.mean_digits))  # fmt: skip
        lines.append("| " + " | ".join([row.label, *cells, _target(row)]) + " |")
    return "\n".join(lines)


def _joined(row: Row, values: list, digits: int) -> str:
    return row.joint.join(f"{v:.{digits}f}" if is_number(v) else "-" for v in values)


def _target(row: Row) -> str:
    rule = TARGETS.get(row.keys[0]) if len(row.keys) == 1 else None
    return "" if rule is None else _rule_text(rule)


def _rule_text(rule: tuple[str, float]) -> str:
    return f"{_SYMBOL[rule[0]]} {rule[1]:.4g}"


def targets_table(results: dict) -> str:
    """The table (Markdown, no trailing newline) of every target ``results``' summary judged,
    in ``bench.TARGETS``' order: the worst house's value (the one judged), the mean over the
    houses, the target and whether it was met."""
    labels = {row.keys[0]: row.label for row in ROWS if len(row.keys) == 1} | _TARGET_LABELS
    summary = results.get("summary", {})
    lines = ["| figure | worst house | mean | target | met |", "|" + " --- |" * 5]
    for key, rule in TARGETS.items():
        judged = summary.get(key)
        if judged is None:
            continue
        met = {True: "yes", False: "**no**"}.get(judged.get("met"), "-")
        cells = [_figure(judged.get(k)) for k in ("worst", "mean")]
        row = [labels.get(key, f"`{key}`"), *cells, _rule_text(rule), met]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _figure(value) -> str:
    if not is_number(value) or not math.isfinite(value):
        return "-"
    if isinstance(value, int):
        return str(value)
    digits = next(d for bound, d in ((100, 0), (10, 1), (1, 2), (0, 3)) if abs(value) >= bound)
    return f"{value:.{digits}f}"


HEADLINE = (HEADLINE_START, HEADLINE_END)
TARGETS_MARKERS = (TARGETS_START, TARGETS_END)
_NAMES = {HEADLINE: "headline table", TARGETS_MARKERS: "targets table"}


def headline_bounds(readme: Path) -> tuple[list[str], int, int]:
    """(``readme``'s lines, the headline table's start marker's line, its end marker's line);
    an ``InputError`` naming the file unless it is a UTF-8 file whose markers are each a line
    of its own, once, the start first."""
    if not Path(readme).is_file():
        raise InputError(readme, "no such Markdown file to write the headline table into")
    try:
        lines = Path(readme).read_text(encoding="utf-8").splitlines(keepends=True)
    except UnicodeDecodeError as err:
        raise InputError(readme, f"not UTF-8 text ({err.reason} at byte {err.start})") from None
    return lines, *_marked_span(readme, lines, HEADLINE)


def _marked_span(readme: Path, lines: list[str], markers: tuple[str, str]) -> tuple[int, int]:
    found = [[n for n, line in enumerate(lines) if line.strip() == m]
             for m in markers]  # fmt: skip
    if [len(f) for f in found] != [1, 1] or found[0][0] > found[1][0]:
        counts = f"{len(found[0])} start and {len(found[1])} end lines"
        both = f"{markers[0]!r} and {markers[1]!r}"
        raise InputError(readme, f"no {_NAMES[markers]}'s markers ({counts}, or the end first):"
                         f" put {both} on lines of their own where the table goes")  # fmt: skip
    return found[0][0], found[1][0]


def _spliced(lines: list[str], start: int, end: int, table: str) -> list[str]:
    return [*lines[: start + 1], table + "\n", *lines[end:]]


def with_headline(readme: Path, table: str) -> str:
    """``readme``'s text with ``table`` between its headline markers (``headline_bounds``)."""
    return "".join(_spliced(*headline_bounds(readme), table))


def bench_tables_bounds(readme: Path) -> tuple[list[str], int, int]:
    """``headline_bounds`` of ``readme``, having also checked the targets table's markers
    where the file has either of them."""
    lines, start, end = headline_bounds(readme)
    if _marks_targets(lines):
        _marked_span(readme, lines, TARGETS_MARKERS)
    return lines, start, end


def _marks_targets(lines: list[str]) -> bool:
    return any(line.strip() in (TARGETS_START, TARGETS_END) for line in lines)


def with_bench_tables(readme: Path, results: dict) -> str:
    """``readme``'s text with the headline table of ``results`` between its markers and,
    where the file marks a place for it, the targets table between its."""
    lines = _spliced(*bench_tables_bounds(readme), headline_table(results))
    if _marks_targets(lines):
        start, end = _marked_span(readme, lines, TARGETS_MARKERS)
        lines = _spliced(lines, start, end, targets_table(results))
    return "".join(lines)
