"""The ``ssod`` command line.

Bad input ends with one line naming the file and the problem and exit code 2; anything else
that goes wrong is an internal error, exit code 1, with the traceback only under ``--debug``.
"""

from __future__ import annotations

import sys
import traceback
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mapping.errors import NO_SPACE, NO_SPACE_PROBLEM, InputError
from tools.config import (
    BENCH_PRESET,
    BENCH_QUICK_PRESET,
    DEMO_PRESET,
    SHORT_TRAINING,
    SsodConfig,
    commented_yaml,
    load_config,
    with_overrides,
)

_SHORT_STEPS = SHORT_TRAINING["perception"]["embedding"]["steps"]  # --quick's, in its help

if TYPE_CHECKING:  # the commands import these themselves, so `ssod --help` stays quick
    from tools.seqinfo import SequenceInfo
    from tools.synth.world import WorldSummary

# "\b" keeps click from re-wrapping the block, which would break each example in two.
EXAMPLES = """
Examples:

\b
  ssod demo                                   # a synthetic house, every stage, report.html
  ssod run worlds/h7/grid_1 --test worlds/h7/grid_2 --out runs/h7   # the whole pipeline
  ssod compare worlds/h7/grid_1 --out runs/cmp   # ground-truth against estimated poses
  ssod batch homes.yaml --out runs/homes      # many homes as Ray tasks; SUMMARY.md
  ssod import robot.bag --out seq/robot       # a ROS 1/2 bag or MCAP file as a TUM folder
  ssod rerun runs/h7 --out h7.rrd             # a Rerun recording of a run
  ssod synth --out worlds/house7 --seed 7     # a world: two scans, robot tour + grid scan
  ssod info worlds/house7/grid_1              # what a sequence holds (AVD or TUM folder)
  ssod info rgbd_dataset_freiburg1_desk --fx 517.3 --fy 516.5 --cx 318.6 --cy 255.3
  ssod config > my.yaml && ssod --config my.yaml synth --out worlds/mine
  ssod map worlds/house7/grid_1 --out runs/g1 # poses, map (then the perception stages:)
  ssod propose runs/g1 && ssod associate runs/g1 && ssod train runs/g1 && ssod embed runs/g1
  ssod embed runs/g2 --model runs/g1/embedder.pt --gallery runs/g1   # retrieval R@1
  ssod bench                                  # the benchmark suite -> bench/results.json
"""

app = typer.Typer(
    name="ssod",
    help="Self-supervised object discovery and detection from a robot's RGB-D frames.",
    epilog=EXAMPLES,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    add_completion=False,
)
DEMO_OUT = Path("runs/demo")
console = Console()
errors = Console(stderr=True)

# Typer 0.2x ships its own copy of click, with its own exception classes; these names find the
# classes of whichever click this typer runs on, so usage errors never pass for internal errors.
_CLICK_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
_ABORT = typer.Abort
ABORTED = 130  # the shell's code for a run ended by Ctrl-C


class State:
    config_path: Path | None = None
    debug: bool = False


def _config() -> SsodConfig:
    return load_config(State.config_path)


@app.callback()
def _options(
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="YAML config over the defaults.")
    ] = None,
    debug: Annotated[
        bool, typer.Option("--debug", help="Show tracebacks of internal errors.")
    ] = False,
) -> None:
    State.config_path = config
    State.debug = debug


@app.command("config")
def config_command(
    out: Annotated[
        Path | None, typer.Option("--out", help="Write it to this file instead.")
    ] = None,
    demo: Annotated[
        bool, typer.Option("--demo", help="The demo's: its preset under --config.")
    ] = False,
) -> None:
    """Print the resolved configuration (defaults plus --config) as commented YAML."""
    config = load_config(State.config_path, DEMO_PRESET) if demo else _config()
    text = commented_yaml(config) + "\n"
    if out is None:
        sys.stdout.write(text)
        return
    from mapping.imageio import atomic_write_text

    atomic_write_text(out, text)
    console.print(f"wrote {escape(str(out))}")


@app.command("synth")
def synth_command(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="World folder to create (must not exist).")
    ],
    seed: Annotated[
        int | None, typer.Option("--seed", help="World seed (default: config).")
    ] = None,
    instances: Annotated[int | None, typer.Option("--instances", help="Object instances.")] = None,
    rooms: Annotated[
        int | None, typer.Option("--rooms", help="Exact number of rooms (1-4).")
    ] = None,
    frames: Annotated[int | None, typer.Option("--frames", help="Frames per capture.")] = None,
    captures: Annotated[str | None, typer.Option("--captures", help="e.g. trajectory,grid")] = None,
    scans: Annotated[int | None, typer.Option("--scans", help="1 or 2 scans of the house.")] = None,
) -> None:
    """Generate a synthetic house world in AVD's layout (plus TUM's files) and summarise it."""
    config = _synth_overrides(_config(), seed, instances, rooms, frames, captures, scans)
    _generate_and_show(out, config)


def _synth_overrides(
    config: SsodConfig,
    seed: int | None,
    instances: int | None,
    rooms: int | None,
    frames: int | None,
    captures: str | None,
    scans: int | None,
) -> SsodConfig:
    values = {"seed": seed, "instances": instances, "scans": scans}
    if rooms is not None:
        values.update(rooms_min=rooms, rooms_max=rooms)
    if captures is not None:
        values["captures"] = [c.strip() for c in captures.split(",") if c.strip()]
    config = with_overrides(config, "synth", **values)
    if frames is not None:
        data = config.synth.model_dump(mode="json")
        data["trajectory"]["frames"] = frames
        data["grid"]["frames"] = frames
        config = with_overrides(config, "synth", trajectory=data["trajectory"], grid=data["grid"])
    return config


def _generate_and_show(out: Path, config: SsodConfig) -> None:
    from tools.synth.world import generate_world

    _show_world(_run_stage(generate_world, out, config.synth))


def _progress_ticker():
    """A progress display and its ``tick(task, done, total)``, one bar per task.

    The bar starts at the first tick: a run refused up front (say, --out is taken) then prints
    its one error line and nothing else.
    """
    bar = _progress()
    tasks: dict[str, int] = {}

    def tick(task: str, done: int, total: int, note: str = "") -> None:
        if not tasks:
            bar.start()
        if task not in tasks:
            tasks[task] = bar.add_task(task, total=total, note="")
        # The pipeline opens a stage's bar at 0/1 and closes it at 1/1; a stage that counted
        # its own work (frames, steps) in between keeps its count, and its last note.
        finished = done >= total
        counted = next(t.total for t in bar.tasks if t.id == tasks[task])
        if finished and counted > total:
            done = total = int(counted)
        fields = {"note": note} if note or not finished else {}
        bar.update(tasks[task], completed=done, total=total, **fields)

    return bar, tick


def _stop(bar: Progress) -> None:
    # A bar never started would still print an empty line, ahead of a one-line error.
    if bar.live.is_started:
        bar.stop()


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description:>14}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[note]}"),
        console=errors,
        transient=False,
    )


def _show_world(summary: WorldSummary) -> None:
    from collections import Counter

    cats = Counter(i.category for i in summary.instances)
    alike = sum(i.alike_of is not None for i in summary.instances)
    console.print(
        f"[bold]world[/] {escape(str(summary.path))}  seed {summary.seed}, {summary.rooms} rooms, "
        f"{len(summary.instances)} instances ({', '.join(f'{n} {c}' for c, n in cats.items())}; "
        f"{alike} look-alike pairs)"
    )
    table = Table("scene", "capture", "scan", "frames", "boxes", "instances seen", "frames/s")
    for s in summary.scenes:
        # A world read back from disk has no timings (world.json keeps none).
        fps = f"{s.frames / s.render_s:.1f}" if s.render_s > 0 else "-"
        counts = (s.scan, s.frames, s.boxes, s.instances_seen)
        table.add_row(s.name, s.kind, *map(str, counts), fps)
    console.print(table)


@app.command("demo")
def demo_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Where the demo goes.")] = DEMO_OUT,
) -> None:
    """The main job on the embedded default: generate the demo house (seed 23, two scans, kept
    for later runs), run every stage on it, print the headline figures and the report's path."""
    from tools.demo import demo

    result = _run_stage(demo, out, load_config(State.config_path, DEMO_PRESET))
    _show_world(result["world"])
    _show_run(result)
    console.print(f"demo took {result['seconds']:.0f} s; report: "
                  f"{escape(str(Path(result['out']) / 'report.html'))}")  # fmt: skip


@app.command("map")
def map_command(
    path: Annotated[Path, typer.Argument(help="A sequence folder (AVD scene or TUM).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder for the results.")],
    poses: Annotated[
        str | None, typer.Option("--poses", help="gt, estimate (default) or refine.")
    ] = None,
    format: Annotated[str | None, typer.Option("--format", help="auto, tum or avd.")] = None,
    resize_width: Annotated[
        int | None, typer.Option("--resize-width", help="Read at this width.")
    ] = None,
) -> None:
    """Poses for every frame (given, estimated or refined), the fused map, the trajectory error."""
    from tools.mapping_stage import run
    from tools.seqinfo import open_configured

    config = with_overrides(_config(), "reader", format=format, resize_width=resize_width)
    config = with_overrides(config, "mapping", poses=poses)
    seq = open_configured(path, config.reader)
    outcome = _run_stage(run, seq, out, config)
    m = outcome.metrics["mapping"]
    lost = outcome.estimate.lost_frames
    if lost:
        errors.print(
            f"warning: tracking lost on {len(lost)} frames (first {lost[0]}, last {lost[-1]}): "
            "they kept the last motion; see metrics.json",
            markup=False,
        )
    columns = ("frames", "keyframes", "loops kept/dropped", "lost", "ATE m", "ATE %path",
               "poses s", "map s", "frames/s")  # fmt: skip
    table = Table(*columns, title=f"{escape(str(path))}: {m['mode']}")
    ate = m.get("ate_rmse_m")
    table.add_row(
        str(m["frames"]),
        str(m["keyframes"]),
        f"{m['loops_accepted']} / {m['loops_rejected']}",
        str(m["lost_frames"]),
        "-" if ate is None else f"{ate:.3f}",
        "-" if ate is None else f"{m['ate_pct_path']:.2f}",
        f"{m['seconds']['poses']:.1f}",
        f"{m['seconds']['tsdf']:.1f}",
        f"{m['fps']:.1f}",
    )
    console.print(table)
    if m["graph"]:
        console.print(escape(m["graph"]))
    console.print(
        f"run folder: {escape(str(out))} (trajectory.tum, map.ply, mesh.ply, metrics.json)"
    )


def _run_stage(stage, *args, **kwargs):
    """Run a stage with a progress display, stopping the display however the stage ends."""
    bar, tick = _progress_ticker()
    try:
        return stage(*args, progress=tick, **kwargs)
    finally:
        _stop(bar)


def _show_figures(title: str, figures: dict) -> None:
    table = Table("figure", "value", title=title)
    for key, value in figures.items():
        if not isinstance(value, dict):
            table.add_row(key, escape(_figure(value)))
    console.print(table)


@app.command("propose")
def propose_command(
    run: Annotated[Path, typer.Argument(help="A run folder (from `ssod map`, or new).")],
    sequence: Annotated[
        Path | None, typer.Option("--sequence", help="Start the run folder on this sequence.")
    ] = None,
    source: Annotated[
        str | None, typer.Option("--source", help="geometric (default), rpn or gt.")
    ] = None,
) -> None:
    """Class-agnostic proposals of every frame -> proposals.csv (recall against annotations)."""
    from tools.perception_stage import propose
    from tools.runs import start_run
    from tools.seqinfo import open_configured

    config = with_overrides(_config(), "perception.proposals", source=source)
    if sequence is not None:
        open_configured(sequence, config.reader)  # a bad sequence fails before any file is made
        start_run(run, sequence)
    figures = _run_stage(propose, run, config)
    _show_figures(f"{escape(str(run))}: proposals", figures)


@app.command("associate")
def associate_command(
    run: Annotated[Path, typer.Argument(help="A run folder with proposals.csv.")],
    rule: Annotated[str | None, typer.Option("--rule", help="improved (default) or paper.")] = None,
) -> None:
    """Proposals associated across frames by depth and poses -> pairs.csv (scored per pose
    source where the sequence has annotations)."""
    from tools.perception_stage import associate_run

    config = with_overrides(_config(), "perception.association", rule=rule)
    figures = _run_stage(associate_run, run, config)
    table = Table("poses", "rule", "pairs", "precision", "recall", "F1", "frame pairs/s")
    for name, f in figures["per_pose_source"].items():
        table.add_row(
            name,
            f["rule"],
            str(f["pairs"]),
            *(_figure(f.get(k)) for k in ("precision", "recall", "f1", "frame_pairs_per_s")),
        )
    console.print(table)


@app.command("train")
def train_command(
    run: Annotated[Path, typer.Argument(help="A run folder with pairs.csv.")],
    steps: Annotated[int | None, typer.Option("--steps", help="Training steps.")] = None,
    kind: Annotated[str | None, typer.Option("--kind", help="cnn (default) or frcnn.")] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Go on from checkpoints/last.pt.")
    ] = False,
) -> None:
    """Train the embedding by the self-supervision -> embedder.pt, training_curve.png."""
    from tools.perception_stage import train

    config = with_overrides(_config(), "perception.embedding", steps=steps, kind=kind)
    figures = _run_stage(train, run, config, resume=resume)
    _show_figures(f"{escape(str(run))}: training", figures)


@app.command("embed")
def embed_command(
    run: Annotated[Path, typer.Argument(help="A run folder with proposals.csv.")],
    model: Annotated[
        Path | None, typer.Option("--model", help="embedder.pt (default: the run's own).")
    ] = None,
    gallery: Annotated[
        Path | None,
        typer.Option("--gallery", help="Run folder of another scan: retrieval R@1 against it."),
    ] = None,
) -> None:
    """Embed every proposal -> embeddings.npy (and retrieval R@1 against a gallery run)."""
    from tools.perception_stage import embed

    figures = _run_stage(embed, run, _config(), model_path=model, gallery=gallery)
    _show_figures(f"{escape(str(run))}: embedding", figures)


@app.command("discover")
def discover_command(
    run: Annotated[Path, typer.Argument(help="A run folder with embeddings.npy.")],
    bandwidth: Annotated[
        float | None, typer.Option("--bandwidth", help="Mean-shift bandwidth (default: config).")
    ] = None,
) -> None:
    """Object discovery: mean-shift over the embeddings -> clusters.json, cluster_montage.png
    (and, with annotations, precision/recall over bandwidths and a t-SNE plot)."""
    from tools.discovery_stage import discover

    figures = _run_stage(discover, run, _config(), bandwidth=bandwidth)
    sweep = figures.pop("sweep", [])
    _show_figures(f"{escape(str(run))}: discovery", figures)
    if sweep:
        table = Table("bandwidth", "clusters", "precision", "recall", title="bandwidth sweep")
        for s in sweep:
            table.add_row(
                _figure(s["bandwidth"]), str(s["clusters"]),
                _figure(s["precision"]), _figure(s["recall"]),
            )  # fmt: skip
        console.print(table)


@app.command("label")
def label_command(
    run: Annotated[Path, typer.Argument(help="A run folder with clusters.json.")],
    redo: Annotated[bool, typer.Option("--redo", help="Ask again for answered clusters.")] = False,
    limit: Annotated[
        int | None, typer.Option("--limit", help="Ask about the largest N clusters only.")
    ] = None,
) -> None:
    """Name whole clusters (SSOD-Cluster's labels, no boxes drawn) -> labels.yaml. Each
    cluster's crops are written to label_views/; Enter skips a cluster, q stops (answers so
    far are kept, and a rerun goes on from there)."""
    from tools.labelling import label

    def ask(question: str, default: str) -> str:
        return typer.prompt(question, default=default, show_default=bool(default))

    def tell(line: str) -> None:
        console.print(escape(line))

    result = label(run, _config(), ask, tell, redo=redo, limit=limit)
    console.print(
        f"{len(result['clusters'])} clusters named, {len(result['skipped'])} skipped: "
        f"{escape(str(Path(run) / 'labels.yaml'))}"
    )


@app.command("fewshot")
def fewshot_command(
    train_run: Annotated[Path, typer.Argument(help="Run folder of the training scan.")],
    test_run: Annotated[Path, typer.Argument(help="Run folder of the test scan.")],
    labels: Annotated[
        Path | None,
        typer.Option(
            "--labels",
            help="labels.yaml naming clusters (default: the training "
            "run's, else the oracle on the annotations).",
        ),
    ] = None,  # fmt: skip
) -> None:
    """Few-shot detection scored on the test scan: SSOD-Dist by k, SSOD-Cluster, and the
    supervised and untrained baselines -> TEST_RUN/fewshot/ (COCO files, detectors, plot)."""
    from tools.fewshot_stage import fewshot

    summary = _run_stage(fewshot, train_run, test_run, _config(), labels=labels)
    _show_fewshot(summary)
    console.print(f"COCO files and detectors in {escape(str(Path(test_run) / 'fewshot'))}")


def _show_fewshot(summary: dict) -> None:
    rows = (
        ("SSOD-Dist", summary["ssod_dist"]),
        ("supervised", summary["baseline"]["supervised"]),
        ("untrained NN", summary["baseline"]["untrained"]),
        ("supervised Faster R-CNN", summary["baseline"].get("supervised_frcnn", {"map50": {}})),
    )
    shots = sorted({k for _, r in rows for k in r["map50"]}, key=lambda k: int(k[1:]))
    table = Table("method", *shots, title="mAP @ IoU 0.5 (per instance, mean over draws)")
    for name, r in rows:
        if r["map50"]:
            table.add_row(name, *(_figure(r["map50"].get(k)) for k in shots))
    cluster = summary["ssod_cluster"]
    table.add_row(
        f"SSOD-Cluster, {cluster['detector']} ({cluster['labels_spent']} labels)",
        *([_figure(cluster["map50"])] * len(shots)),
    )
    console.print(table)
    per = summary["ssod_dist"]["per_category"]
    if per:
        k = "k5" if "k5" in per else next(iter(per))
        categories = list(per[k])
        table = Table("method", *categories, title=f"AP by category ({k}; SSOD-Cluster)")
        table.add_row(f"SSOD-Dist {k}", *(_figure(per[k][c]) for c in categories))
        table.add_row(
            "SSOD-Cluster", *(_figure(cluster["per_category"].get(c)) for c in categories)
        )
        console.print(table)


@app.command("detect")
def detect_command(
    model: Annotated[Path, typer.Argument(help="A detector file (fewshot/detector_*.pt).")],
    sequence: Annotated[Path, typer.Argument(help="A sequence folder (AVD or TUM).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for detections.json and frames.")],
    draw: Annotated[
        bool, typer.Option("--draw", help="Also draw the detections on the frames.")
    ] = False,
    min_score: Annotated[
        float, typer.Option("--min-score", help="Least score a drawn detection has.")
    ] = 0.5,
) -> None:
    """Apply a detector to every frame of a sequence -> detections.json (COCO results)."""
    from tools.fewshot_stage import detect

    result = _run_stage(detect, model, sequence, out, _config(), draw=draw, min_score=min_score)
    _show_figures(f"{escape(str(out))}: detections", result)


@app.command("export")
def export_command(
    run: Annotated[Path, typer.Argument(help="A run folder with clusters.json.")],
) -> None:
    """The object map: each cluster a 3D object (merged where they overlap) -> objects.json,
    objects/*.ply, object_map.ply."""
    from tools.objects_stage import object_map

    figures = _run_stage(object_map, run, _config())
    _show_figures(f"{escape(str(run))}: objects", figures)


@app.command("moved")
def moved_command(
    run_a: Annotated[Path, typer.Argument(help="The earlier scan's run folder.")],
    run_b: Annotated[Path, typer.Argument(help="The later scan's run folder.")],
) -> None:
    """What moved between two scans: objects matched by embedding and position -> moved.json,
    moved_map.ply in RUN_B (run `ssod align RUN_A RUN_B` first unless both use GT poses)."""
    from tools.objects_stage import moved

    figures = moved(run_a, run_b, _config())
    _show_figures(f"{escape(str(run_b))}: what moved", figures)


@app.command("align")
def align_command(
    run_a: Annotated[Path, typer.Argument(help="The reference run folder (scan A).")],
    run_b: Annotated[Path, typer.Argument(help="The run folder to bring into A's frame.")],
    voxel: Annotated[float, typer.Option("--voxel", help="Registration voxel (m).")] = 0.08,
) -> None:
    """Register scan B's map to scan A's (global registration, then ICP); records T_A_B."""
    from tools.mapping_stage import align_runs

    record = align_runs(run_a, run_b, voxel_m=voxel, threads=_config().mapping.pose_threads)
    table = Table("fitness", "inlier RMSE m", "accepted", "error deg", "error m")
    table.add_row(
        f"{record['fitness']:.3f}",
        f"{record['inlier_rmse_m']:.4f}",
        "yes" if record["accepted"] else "NO",
        f"{record['error_rotation_deg']:.3f}" if "error_rotation_deg" in record else "-",
        f"{record['error_translation_m']:.4f}" if "error_translation_m" in record else "-",
    )
    console.print(table)
    console.print(f"T_A_B written to {escape(str(run_a))}/alignment.json and {escape(str(run_b))}")
    if not record["accepted"]:
        errors.print("warning: the maps did not align well enough to trust T_A_B", markup=False)


@app.command("run")
def run_command(
    train_seq: Annotated[Path, typer.Argument(help="The training scan (AVD scene or TUM).")],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Run folder (the test scan's in test/).")
    ],
    test: Annotated[
        Path | None, typer.Option("--test", help="A test scan: few-shot detection, what moved.")
    ] = None,
    poses: Annotated[
        str | None, typer.Option("--poses", help="gt, estimate (default) or refine.")
    ] = None,
    from_stage: Annotated[
        str | None, typer.Option("--from", help="Redo from this stage on (map, propose, ...).")
    ] = None,
) -> None:
    """The whole pipeline: poses, map, proposals, association, training, embedding, discovery,
    few-shot detection, object maps, what moved; stages up to date are skipped."""
    from tools.pipeline import run

    config = with_overrides(_config(), "mapping", poses=poses)
    _show_run(_run_stage(run, train_seq, out, config, test_seq=test, from_stage=from_stage))


def _show_run(result: dict) -> None:
    """``ssod run``'s stage table, headline figures and output folders."""
    from tools.pipeline import headline

    out = Path(result["out"])
    table = Table("stage", "", "seconds", title=f"{escape(str(out))}: stages")
    for name, status, seconds in result["stages"]:
        table.add_row(name, status, f"{seconds:.1f}")
    console.print(table)
    _show_figures("headline", dict(headline(result["metrics"])))
    test = " and " + escape(str(out / "test")) if "test" in result["metrics"] else ""
    console.print(f"outputs in {escape(str(out))}{test}")


@app.command("batch")
def batch_command(
    manifest: Annotated[Path, typer.Argument(help="YAML list of homes (README, ssod batch).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the homes' run folders.")],
    address: Annotated[
        str | None,
        typer.Option("--address", help="A Ray cluster to join (default: a local instance)."),
    ] = None,
) -> None:
    """Many homes: each home's `ssod run` as Ray tasks (one after another without Ray);
    DIR/summary.json and DIR/SUMMARY.md with every home's figures and their mean."""
    from tools.batch import SUMMARY_MD, ray_available, run_batch

    if address and not ray_available():
        raise typer.BadParameter("needs Ray: pip install 'ssod[ray]'", param_hint="--address")
    summary = _run_stage(run_batch, manifest, out, _config(), address=address)
    table = Table("home", "status", "task minutes", title="homes")
    for home in summary["homes"]:
        minutes = sum(t.get("seconds", 0.0) for t in home["tasks"]) / 60
        table.add_row(escape(home["name"]), home["status"], f"{minutes:.1f}")
    console.print(table)
    _show_figures("mean over the homes", summary["mean"])
    console.print(f"{summary['wall_seconds'] / 60:.1f} min, {summary['executor']}; summary in "
                  f"{escape(str(out / SUMMARY_MD))} and summary.json")  # fmt: skip
    failed = [h for h in summary["homes"] if h["status"] == "failed"]
    for home in failed:
        errors.print(f"{home['name']}: {home['error']}", markup=False, soft_wrap=True)
    if failed:
        raise typer.Exit(2 if all(h["bad_input"] for h in failed) else 1)


@app.command("compare")
def compare_command(
    sequence: Annotated[Path, typer.Argument(help="An annotated sequence with its own poses.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for both runs and the table.")],
) -> None:
    """The sequence on ground-truth poses and on estimated ones, side by side: ATE,
    association, discovery and object centroid error (what SLAM error costs)."""
    from tools.compare import compare
    from tools.report import COMPARE_ROWS

    record = _run_stage(compare, sequence, out, _config())
    table = Table("", *record["sources"], title=f"{escape(str(sequence))}: poses compared")
    for name, key in COMPARE_ROWS:
        table.add_row(
            name, *(escape(_figure(record["figures"][s][key])) for s in record["sources"])
        )
    console.print(table)
    console.print(f"report: {escape(str(out / 'report.html'))}")


@app.command("report")
def report_command(
    run: Annotated[Path, typer.Argument(help="A run folder (from `ssod run` or the stages).")],
) -> None:
    """Write (again) the run folder's report.html from the files its stages left."""
    from tools.report import write_report

    console.print(f"report: {escape(str(write_report(run, _config())))}")


@app.command("import")
def import_command(
    bag: Annotated[Path, typer.Argument(help="A ROS 1 .bag, ROS 2 bag folder, .mcap or .db3.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The TUM folder to write.")],
    rgb_topic: Annotated[
        str | None, typer.Option("--rgb-topic", help="Colour images (found by type if unset).")
    ] = None,
    depth_topic: Annotated[
        str | None, typer.Option("--depth-topic", help="Depth registered to colour.")
    ] = None,
    info_topic: Annotated[
        str | None, typer.Option("--info-topic", help="Colour camera's CameraInfo.")
    ] = None,
    poses: Annotated[
        bool, typer.Option("--poses/--no-poses", help="The log's tf/odometry as poses.")
    ] = True,
) -> None:
    """A robot log as a TUM folder every command reads: images, intrinsics, the log's poses."""
    from mapping.rosbag import import_bag

    done = import_bag(bag, out, rgb_topic, depth_topic, info_topic, with_poses=poses)
    t = done.topics
    console.print(
        f"{escape(str(out))}: {done.rgb_frames} colour ({escape(t.rgb)}), {done.depth_frames}"
        f" depth ({escape(t.depth)}), intrinsics from {escape(str(t.info))}, "
        + (f"{done.posed_frames} poses from tf/odometry" if done.posed_frames else "no poses")
    )


@app.command("rerun")
def rerun_command(
    run: Annotated[Path, typer.Argument(help="A run folder.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The .rrd file to write.")],
    every: Annotated[int, typer.Option("--every", min=1, help="Every n-th frame.")] = 1,
) -> None:
    """The run as a Rerun recording (frames, proposals, trajectory, map, objects); needs
    pip install 'ssod[rerun]'; view it with `rerun FILE.rrd`."""
    from tools.rerun_export import write_rrd

    written = _run_stage(write_rrd, run, out, _config(), every=every)
    console.print(f"wrote {escape(str(written))} ({written.stat().st_size / 1e6:.1f} MB)")


@app.command("info")
def info_command(
    path: Annotated[Path, typer.Argument(help="A sequence folder (AVD scene or TUM).")],
    format: Annotated[str | None, typer.Option("--format", help="auto, tum or avd.")] = None,
    resize_width: Annotated[
        int | None, typer.Option("--resize-width", help="Read at this width.")
    ] = None,
    intrinsics: Annotated[
        Path | None, typer.Option("--intrinsics", help="TUM intrinsics file.")
    ] = None,
    fx: Annotated[float | None, typer.Option("--fx", help="TUM focal length x (px).")] = None,
    fy: Annotated[float | None, typer.Option("--fy", help="TUM focal length y (px).")] = None,
    cx: Annotated[float | None, typer.Option("--cx", help="TUM principal point x (px).")] = None,
    cy: Annotated[float | None, typer.Option("--cy", help="TUM principal point y (px).")] = None,
) -> None:
    """What a sequence holds: format, frames, resolution, depth range, poses, annotations."""
    from tools.seqinfo import open_configured, sequence_info

    config = with_overrides(
        _config(), "reader", format=format, resize_width=resize_width, intrinsics_file=intrinsics
    )
    override = {k: v for k, v in dict(fx=fx, fy=fy, cx=cx, cy=cy).items() if v is not None}
    info = sequence_info(open_configured(path, config.reader, override))
    table = Table("", "", title=escape(str(path)), show_header=False)
    for key, value in _info_rows(info):
        table.add_row(key, escape(value))
    console.print(table)


def _info_rows(info: SequenceInfo) -> list[tuple[str, str]]:
    boxes = f"{info.boxes} boxes ({info.boxes_ignored} under the size filter)"
    kinds = ", ".join(f"{n} {c}" for c, n in info.categories.items())
    return [
        ("format", info.format),
        ("frames", str(info.frames)),
        (
            "resolution",
            f"{info.width}x{info.height} ({info.camera_model} on disk, read as pinhole)",
        ),
        ("intrinsics", f"fx {info.fx:.2f}  fy {info.fy:.2f}  cx {info.cx:.2f}  cy {info.cy:.2f}"),
        ("duration", f"{info.duration_s:.2f} s"),
        (
            "depth",
            f"{info.depth_min_m:.3f} - {info.depth_max_m:.3f} m, "
            f"{100 * info.depth_valid_share:.1f}% valid",
        ),
        ("poses", f"{info.posed_frames} of {info.frames} frames"),
        ("view graph", f"{info.view_links} links"),
        ("annotations", boxes if info.annotated else "none"),
        ("instances", f"{info.instances_seen} seen of {info.instances}: {kinds}"),
    ]


@app.command("bench")
def bench_command(
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Results file (default: bench.out; with --quick bench.quick_out)."
        ),
    ] = None,
    frames: Annotated[int | None, typer.Option("--frames", help="Frames of each scan.")] = None,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help=f"The first house only, bench.quick_frames a scan, {_SHORT_STEPS} training"
            " steps, no tour; results in bench.quick_out, apart from the full suite's.",
        ),
    ] = False,
    readme: Annotated[
        Path | None,
        typer.Option(
            "--readme",
            help="Write the run's headline table into this Markdown file, between its two"
            " `ssod bench --readme` markers, and its targets table where the file marks it.",
        ),
    ] = None,
    from_results: Annotated[
        bool,
        typer.Option(
            "--from-results",
            help="Run nothing: take the figures from the results file (--out) as they are.",
        ),
    ] = False,
) -> None:
    """Run the benchmark suite (three houses, each through `ssod run`, the baselines and a
    robot tour); results.json and RESULTS.md (tables by stage) are written."""
    from tools.bench import read_results, results_path, run_bench

    if from_results and readme is None:
        raise typer.BadParameter("only writes the headline table: give --readme FILE too",
                                 param_hint="--from-results")  # fmt: skip
    if from_results and frames is not None:
        raise typer.BadParameter("runs nothing, so it takes no --frames",
                                 param_hint="--from-results")  # fmt: skip
    if quick and readme is not None:
        raise typer.BadParameter("the headline table is the full suite's, not one house's",
                                 param_hint="--quick with --readme")  # fmt: skip
    preset = BENCH_QUICK_PRESET if quick else BENCH_PRESET
    config = with_overrides(load_config(State.config_path, preset), "bench",
                            **{"quick_out" if quick else "out": str(out) if out else None,
                               "quick_frames" if quick else "frames": frames})  # fmt: skip
    if readme is not None:
        from tools.headline import bench_tables_bounds

        bench_tables_bounds(readme)  # before a run of half an hour, not after it
    if from_results:
        results = read_results(results_path(config, quick))
    else:
        results = _run_stage(run_bench, config, quick=quick)
    if readme is not None:
        _write_bench_tables(readme, results)
    if from_results:
        return
    suite = results["worlds"][-1]
    minutes = suite.get("suite_minutes", suite.get("suite_minutes_quick"))
    where = escape(str(results_path(config, quick)))
    console.print(f"bench took {minutes:.1f} min; results: {where} and RESULTS.md beside it")
    missed = [k for k, v in results["summary"].items() if v["met"] is False]
    if missed:
        console.print(f"[red]targets missed:[/] {escape(', '.join(missed))}")


def _write_bench_tables(readme: Path, results: dict) -> None:
    from mapping.imageio import atomic_write_text
    from tools.headline import with_bench_tables

    atomic_write_text(readme, with_bench_tables(readme, results))
    console.print(f"bench tables written into {escape(str(readme))}")


def _figure(value: object) -> str:
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # One line per warning, no source location: warnings here are about the user's input.
    errors.print(f"warning: {message}", markup=False, highlight=False, soft_wrap=True)


def main(argv: list[str] | None = None) -> None:
    """Entry point: runs the app and turns failures into one line and an exit code."""
    args = sys.argv[1:] if argv is None else argv
    warnings.showwarning = _show_warning
    debug = "--debug" in args
    try:
        code = app(args=args, prog_name="ssod", standalone_mode=False)
    except _ABORT:
        errors.print("aborted")
        sys.exit(ABORTED)
    except _CLICK_ERROR as err:
        err.show()
        sys.exit(err.exit_code)
    except InputError as err:
        errors.print(f"error: {err}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except OSError as err:
        if err.errno not in NO_SPACE:
            _internal_error(err, debug)
        where = err.filename or "a file being written"
        errors.print(f"error: {where}: {NO_SPACE_PROBLEM}", markup=False,
                     highlight=False, soft_wrap=True)  # fmt: skip
        sys.exit(2)
    except Exception as err:  # noqa: BLE001 - the last line of defence
        _internal_error(err, debug)
    if code == ABORTED:
        # Typer 0.2x turns Ctrl-C into a silent exit code 130 instead of raising Abort.
        errors.print("aborted")
    sys.exit(code if isinstance(code, int) else 0)


def _internal_error(err: Exception, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    else:
        errors.print(_internal_error_line(err), markup=False, highlight=False, soft_wrap=True)
    sys.exit(1)


def _internal_error_line(err: Exception) -> str:
    # Only the message's first line: the promise is one line, and the traceback has the rest.
    message = next(iter(str(err).splitlines()), "")
    return f"internal error: {type(err).__name__}: {message} (rerun with --debug for the traceback)"


if __name__ == "__main__":
    main()
