"""``ssod batch``: many homes, each home's ``ssod run`` cut into tasks that Ray schedules.

A home's run is four tasks over the same run folder: its training scan (poses, map,
proposals), its test scan (the same, at the same time), training (association, training,
embedding; on a GPU where the cluster has one) once the training scan is done, and the rest
(discovery, few-shot detection, object maps, what moved, the report) once both are done. Each
task is ``tools.pipeline.run`` restricted to its stages, so a task retried after its worker
died resumes from the stages the folder holds finished, and the folder ends exactly as one
``ssod run`` of the home would leave it. Without Ray the tasks run one after another here.

``DIR/summary.json`` and ``DIR/SUMMARY.md`` hold every home's headline figures, their mean
over the homes, each stage's seconds and each task's wall time.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mapping import imageio
from mapping.errors import InputError
from tools.config import SsodConfig, first_problem, merged, read_yaml, validated
from tools.pipeline import TEST, headline, read_stages, stage_names, stages_for

Progress = Callable[..., None]
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "SUMMARY.md"
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class HomeEntry(BaseModel):
    """One home of the manifest: a training scan and, optionally, a test scan of it."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="The home's run folder under DIR (letters, digits, . _ -).")
    train: Path = Field(description="The training scan (relative paths: to the manifest).")
    test: Path | None = Field(None, description="A test scan of the same home.")
    poses: Literal["gt", "estimate", "refine"] | None = Field(
        None, description="Pose source (as `ssod run --poses`); null = the config's."
    )
    config: dict = Field(default_factory=dict, description="Config over the batch's, this home.")


class Manifest(BaseModel):
    """What ``ssod batch`` runs: config for every home and the homes."""

    model_config = ConfigDict(extra="forbid")

    config: dict = Field(
        default_factory=dict, description="Config over --config and the defaults, every home."
    )
    homes: list[HomeEntry] = Field(min_length=1, description="The homes, each its own run.")


@dataclass(frozen=True)
class Home:
    """A home ready to run: absolute scan paths, its run folder, its resolved config."""

    name: str
    train: Path
    test: Path | None
    out: Path
    config: SsodConfig


@dataclass(frozen=True)
class Task:
    """A part of a home's run: ``stages`` (those of the run it holds), the tasks it waits for."""

    group: str
    stages: tuple[str, ...]
    after: tuple[str, ...]
    gpu: bool = False


# (group, its stages, the groups it waits for); a group without stages in a run is left out.
GROUPS = (
    ("scan", ("map", "propose"), ()),
    ("test scan", ("map_test", "propose_test"), ()),
    ("training", ("associate", "train", "embed"), ("scan",)),
    ("rest", None, ("training", "test scan")),  # None: every stage not named above
)


def read_manifest(path: Path, out: Path, config: SsodConfig) -> list[Home]:
    """The manifest's homes, each with its config resolved (``config`` under the manifest's
    and the home's own); every problem is an InputError naming the manifest."""
    path = Path(path)
    try:
        manifest = Manifest.model_validate(read_yaml(path, "manifest"))
    except ValidationError as err:
        raise InputError(path, first_problem(err, "manifest")) from None
    names = [h.name for h in manifest.homes]
    for name in names:
        if not NAME.fullmatch(name):
            raise InputError(path, f"home name {name!r}: use letters, digits, '.', '_', '-'")
        if names.count(name) > 1:
            raise InputError(path, f"home name {name!r} is given twice")
    base = config.model_dump(mode="json")
    return [_home(path, Path(out), base, manifest.config, entry) for entry in manifest.homes]


def _home(manifest: Path, out: Path, base: dict, shared: dict, entry: HomeEntry) -> Home:
    where = f"{manifest} (home {entry.name})"
    data = merged(merged(base, shared), entry.config)
    if entry.poses:
        data = merged(data, {"mapping": {"poses": entry.poses}})
    folder = manifest.parent
    return Home(
        name=entry.name,
        train=(folder / entry.train).resolve(),
        test=(folder / entry.test).resolve() if entry.test else None,
        out=out / entry.name,
        config=validated(data, where),
    )


def tasks_of(home: Home) -> list[Task]:
    """The home's tasks in an order that runs them (each after what it waits for)."""
    from tools.seqinfo import open_configured

    opened = [open_configured(p, home.config.reader) for p in (home.train, home.test) if p]
    annotated = all(seq.has_annotations for seq in opened)
    names = [s.name for s in stages_for(home.test is not None, annotated)]
    named = {n for _, stages, _ in GROUPS if stages for n in stages}
    tasks, present = [], set()
    for group, stages, after in GROUPS:
        mine = tuple(n for n in names if (n in stages if stages else n not in named))
        if not mine:
            continue
        present.add(group)
        waits = tuple(a for a in after if a in present)
        tasks.append(Task(group, mine, waits, gpu=group == "training"))
    return tasks


def run_group(home: Home, stages: list[str], cpus: float | None = None, *_after) -> dict:
    """One task: the home's ``stages`` on ``cpus`` of the machine's cores (None: all of them;
    ``_after`` are the results of the tasks it waited for, which Ray hands over once they are
    done)."""
    from perception.frame_pool import share_cores
    from tools.pipeline import run

    share_cores(None if cpus is None else max(1, int(cpus)))
    started = time.perf_counter()
    result = run(home.train, home.out, home.config, home.test, only=stages, beside=False)
    return {"stages": result["stages"], "seconds": time.perf_counter() - started}


class OneAfterAnother:
    """Tasks run here, in the order they were handed in (each after what it waits for); a
    task whose upstream failed fails with it, unrun."""

    kind = "one after another (Ray is not installed)"

    def __init__(self) -> None:
        self._queue: list[tuple[str, Home, Task, list[str]]] = []
        self._failed: dict[str, BaseException] = {}
        self.resources: dict = {}

    def submit(self, key: str, home: Home, task: Task, after: list[str], cpus: float) -> str:
        self._queue.append((key, home, task, after))
        return key

    def next_done(self, pending: list[str]) -> tuple[str, dict | BaseException]:
        key, home, task, after = next(entry for entry in self._queue if entry[0] in pending)
        self._queue = [entry for entry in self._queue if entry[0] != key]
        try:
            upstream = next((self._failed[a] for a in after if a in self._failed), None)
            if upstream is not None:
                raise upstream
            return key, run_group(home, list(task.stages))
        except Exception as error:  # noqa: BLE001 - the home fails, the batch goes on
            self._failed[key] = error
            return key, error

    def close(self) -> None:
        pass


class RayTasks:
    """Tasks as Ray remote calls, joined to the cluster at ``address`` or a local instance."""

    def __init__(self, address: str | None, retries: int, gpus: float) -> None:
        import logging

        import ray

        self._ray = ray
        if address:
            ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
        else:
            from perception.threads import available_cores

            ray.init(num_cpus=available_cores(), include_dashboard=False,
                     logging_level=logging.ERROR, log_to_driver=False)  # fmt: skip
        self.resources = {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")}
        self.kind = f"Ray at {address}" if address else "Ray, a local instance"
        self._gpus = gpus if self.resources.get("GPU", 0) >= gpus > 0 else 0
        # Bad input fails the same way however often it is tried: only other errors retry.
        retry = [OSError, RuntimeError, MemoryError]
        self._remote = ray.remote(max_retries=retries, retry_exceptions=retry)(run_group)
        self._refs: dict = {}

    def submit(self, key: str, home: Home, task: Task, after: list[str], cpus: float) -> str:
        upstream = [self._refs[a] for a in after]
        options = {"num_cpus": cpus, "num_gpus": self._gpus if task.gpu else 0, "name": key}
        self._refs[key] = self._remote.options(**options).remote(home, list(task.stages),
                                                                 cpus, *upstream)  # fmt: skip
        return key

    def next_done(self, pending: list[str]) -> tuple[str, dict | BaseException]:
        by_ref = {self._refs[k]: k for k in pending}
        ready, _ = self._ray.wait(list(by_ref), num_returns=1)
        key = by_ref[ready[0]]
        try:
            return key, self._ray.get(ready[0])
        except Exception as error:  # noqa: BLE001 - the home fails, the batch goes on
            return key, _cause(error)

    def close(self) -> None:
        self._ray.shutdown()


def _cause(error: BaseException) -> BaseException:
    """The error a task raised, out of Ray's wrapper (a failed dependency's, for a task that
    waited on it)."""
    while getattr(error, "cause", None) is not None and error.cause is not error:
        error = error.cause
    return error


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run_batch(
    manifest: Path,
    out: Path,
    config: SsodConfig,
    address: str | None = None,
    progress: Progress | None = None,
) -> dict:
    """Every home of ``manifest`` into ``out/<name>``; returns the summary (also written)."""
    from tools.runs import refuse_other_sequence

    clock = time.perf_counter()
    out = Path(out)
    homes = read_manifest(manifest, out, config)
    # Every home is checked before any task starts: bad input fails the batch up front.
    plans = {}
    for home in homes:
        for folder, seq in (("", home.train), (TEST, home.test)):
            if seq is not None:
                refuse_other_sequence(home.out / folder, seq)
        plans[home.name] = tasks_of(home)
    if address is None and not ray_available():
        warnings.warn(
            "Ray is not installed (pip install 'ssod[ray]'): the homes run one after another",
            stacklevel=2,
        )
        executor = OneAfterAnother()
    else:
        executor = RayTasks(address, config.batch.retries, config.batch.training_gpus)
    try:
        outcomes = _run_tasks(executor, homes, plans, config, progress)
    finally:
        executor.close()
    summary = _summary(manifest, out, homes, plans, outcomes, executor, clock)
    imageio.atomic_write_text(out / SUMMARY_JSON, json.dumps(summary, indent=2))
    imageio.atomic_write_text(out / SUMMARY_MD, summary_markdown(summary))
    return summary


def _run_tasks(executor, homes: list[Home], plans: dict, config: SsodConfig, progress) -> dict:
    """Each task's result or error by ``home/group``, submitted in dependency order."""
    from perception.threads import torch_threads

    threads = torch_threads(config.perception.embedding.threads)
    heavy = config.batch.training_cpus or min(threads, executor.resources.get("CPU", threads))
    pending, outcomes = [], {}
    for home in homes:
        for task in plans[home.name]:
            cpus = config.batch.scan_cpus if "scan" in task.group else heavy
            after = [f"{home.name}/{a}" for a in task.after]
            pending.append(executor.submit(f"{home.name}/{task.group}", home, task, after, cpus))
        if progress:
            progress(home.name, 0, len(plans[home.name]))
    total = len(pending)
    if progress:
        progress("all tasks", 0, total)
    while pending:
        key, outcome = executor.next_done(pending)
        pending.remove(key)
        outcomes[key] = outcome
        if progress:
            progress("all tasks", len(outcomes), total, f"{len(pending)} to go")
            name, group = key.split("/", 1)
            done = sum(1 for k in outcomes if k.startswith(f"{name}/"))
            failed = isinstance(outcome, BaseException)
            note = f"{group} failed" if failed else f"{group} done"
            progress(name, done, len(plans[name]), note)
    return outcomes


def _summary(manifest, out, homes, plans, outcomes, executor, clock) -> dict:
    from tools.runs import read_metrics

    rows = []
    for home in homes:
        tasks, failure = [], None
        for task in plans[home.name]:
            outcome = outcomes[f"{home.name}/{task.group}"]
            if isinstance(outcome, BaseException):
                failure = failure or outcome
                tasks.append({"group": task.group, "status": "failed"})
            else:
                tasks.append({"group": task.group, "status": "done", **outcome})
        metrics = {"train": read_metrics(home.out)}
        if home.test is not None:
            metrics["test"] = read_metrics(home.out / TEST)
        rows.append({
            "name": home.name,
            "out": str(home.out),
            "status": "failed" if failure else "done",
            "error": _error_line(failure) if failure else None,
            "bad_input": isinstance(failure, InputError),
            "tasks": tasks,
            "stage_seconds": finished_stage_seconds(home.out),
            "headline": dict(headline(metrics)),
        })  # fmt: skip
    return {
        "manifest": str(Path(manifest).resolve()),
        "out": str(out),
        "executor": executor.kind,
        "resources": executor.resources,
        "wall_seconds": time.perf_counter() - clock,
        "homes": rows,
        "mean": mean_figures([r for r in rows if r["status"] == "done"]),
    }


def _error_line(error: BaseException) -> str:
    if isinstance(error, InputError):
        return f"error: {error}"
    first = next(iter(str(error).splitlines()), "")
    return f"internal error: {type(error).__name__}: {first}"


def mean_figures(rows: list[dict]) -> dict:
    """Each numeric headline figure's mean over the homes that have it (the paper's figures
    are means over train/test pairs)."""
    values: dict[str, list[float]] = {}
    for row in rows:
        for name, value in row["headline"].items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                values.setdefault(name, []).append(float(value))
    return {name: sum(v) / len(v) for name, v in values.items()}


def summary_markdown(summary: dict) -> str:
    """SUMMARY.md: headline figures (a column per home and the mean), each stage's seconds,
    each task's wall time."""
    homes = summary["homes"]
    names = [h["name"] for h in homes]
    lines = [
        "# ssod batch",
        "",
        f"{len(homes)} home{'s' * (len(homes) != 1)}, {summary['executor']},"
        f" {summary['wall_seconds'] / 60:.1f} min"
        f" wall; resources {summary['resources'] or 'this machine'}.",
        "",
        "| figure | " + " | ".join(names) + " | mean |",
        "| --- |" + " --- |" * (len(names) + 1),
    ]
    figures = list(dict.fromkeys(n for h in homes for n in h["headline"]))
    for figure in figures:
        cells = [_cell(h["headline"].get(figure)) for h in homes]
        lines.append(
            f"| {figure} | " + " | ".join(cells) + f" | {_cell(summary['mean'].get(figure))} |"
        )
    failed = [h for h in homes if h["status"] == "failed"]
    if failed:
        lines += ["", "## Failed", ""] + [f"- {h['name']}: {h['error']}" for h in failed]
    lines += ["", "## Seconds per stage", "", "| stage | " + " | ".join(names) + " |",
              "| --- |" + " --- |" * len(names)]  # fmt: skip
    seconds = [h["stage_seconds"] for h in homes]
    order = stage_names()
    for stage in sorted({s for per in seconds for s in per}, key=order.index):
        lines.append(f"| {stage} | " + " | ".join(_cell(per.get(stage)) for per in seconds) + " |")
    lines += ["", "## Wall seconds per task", "", "| task | " + " | ".join(names) + " |",
              "| --- |" + " --- |" * len(names)]  # fmt: skip
    walls = [{t["group"]: t.get("seconds") for t in h["tasks"]} for h in homes]
    for group in dict.fromkeys(g for per in walls for g in per):
        lines.append(f"| {group} | " + " | ".join(_cell(per.get(group)) for per in walls) + " |")
    return "\n".join(lines) + "\n"


def finished_stage_seconds(run: Path) -> dict[str, float]:
    """Each finished stage's seconds as the run folder's stages.json has them (a failed task's
    stages that finished before the failure included)."""
    return {name: entry.get("seconds") for name, entry in read_stages(run)["stages"].items()}


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)
