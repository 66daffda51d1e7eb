"""``ssod run``: every stage, from a training scan (and a test scan) to the object map, each
skipped while its outputs are up to date.

``RUN/`` is the training scan's run folder and ``RUN/test/`` the test scan's. Each stage is one
of the stage modules' ``run``-like entries; stages talk through the files of those folders, so
each reruns alone. ``RUN/stages.json`` records the key each stage last finished with: a hash of
the config sections it reads, the sequences, and the keys of the stages whose outputs it reads.
A stage is up to date when its key is unchanged and its outputs exist; a changed section reruns
the stages that read it and every stage after them. A stage cut off is rerun (training resumes
from its last checkpoint when its key is unchanged); ``from_stage`` reruns that stage and all
after it.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from mapping import imageio
from mapping.errors import InputError
from perception.frame_pool import share_cores, shared_cores
from perception.threads import available_cores
from tools.config import SsodConfig
from tools.runs import lookup

Progress = Callable[..., None]
STAGES_JSON = "stages.json"
STAGES_LOCK = ".stages.lock"
TEST = "test"


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline: ``sections`` are the dotted config sections its outputs
    depend on, ``after`` the stages whose outputs it reads, ``outputs`` its files (relative to
    ``RUN``) that must exist for it to count as done. ``run(out, sequences, config, resume,
    progress)`` gets ``RUN``, the opened sequences by folder ("" and "test"), and whether an
    earlier try with the same key was cut off."""

    name: str
    sections: tuple[str, ...]
    after: tuple[str, ...]
    outputs: tuple[str, ...]
    run: Callable[[Path, dict[str, Path], SsodConfig, bool, Progress | None], dict]


def _map(folder: str):
    def run(out, sequences, config, resume, progress):
        from tools import mapping_stage

        return mapping_stage.run(sequences[folder], out / folder, config, progress).metrics

    return run


def _propose(folder: str):
    def run(out, sequences, config, resume, progress):
        from tools.perception_stage import propose

        return propose(out / folder, config, progress)

    return run


def _associate(out, sequences, config, resume, progress):
    from tools.perception_stage import associate_run

    return associate_run(out, config, progress)


def _train(out, sequences, config, resume, progress):
    from tools.perception_stage import train

    return train(out, config, resume=resume and (out / "checkpoints" / "last.pt").is_file(),
                 progress=progress)  # fmt: skip


def _embed(out, sequences, config, resume, progress):
    from tools.perception_stage import embed

    return embed(out, config, progress=progress)


def _embed_test(out, sequences, config, resume, progress):
    from tools.perception_stage import EMBEDDER, embed

    return embed(out / TEST, config, model_path=out / EMBEDDER, gallery=out, progress=progress)


def _discover(folder: str):
    def run(out, sequences, config, resume, progress):
        from tools.discovery_stage import discover

        return discover(out / folder, config, progress=progress)

    return run


def _fewshot(out, sequences, config, resume, progress):
    from tools.fewshot_stage import fewshot

    return fewshot(out, out / TEST, config, progress=progress, unscored_ok=True)


def _export(folder: str):
    def run(out, sequences, config, resume, progress):
        from tools.objects_stage import object_map

        return object_map(out / folder, config, progress)

    return run


def _moved(out, sequences, config, resume, progress):
    from tools.mapping_stage import align_runs
    from tools.objects_stage import moved, read_objects

    if not all(read_objects(r)["poses"] == "gt" for r in (out, out / TEST)):
        align_runs(out, out / TEST, threads=config.mapping.pose_threads)  # into one frame
    return moved(out, out / TEST, config)


def _report(out, sequences, config, resume, progress):
    from tools.report import write_report

    write_report(out, config)
    return {}


READER = ("reader",)
MAPPING = ("mapping",)
PROPOSALS = ("perception.proposals",)
EMBEDDING = ("perception.embedding",)

TRAIN_STAGES = (
    Stage("map", READER + MAPPING, (), ("trajectory.tum", "map.ply"), _map("")),
    Stage("propose", READER + PROPOSALS, ("map",), ("proposals.csv",), _propose("")),
    Stage("associate", ("perception.association",), ("propose",), ("pairs.csv",), _associate),
    Stage("train", EMBEDDING, ("associate",), ("embedder.pt",), _train),
    Stage("embed", EMBEDDING, ("train",), ("embeddings.npy",), _embed),
    Stage("discover", ("discovery",) + EMBEDDING, ("embed",), ("clusters.json",), _discover("")),
)
TEST_STAGES = (
    Stage("map_test", READER + MAPPING, (), ("test/trajectory.tum",), _map(TEST)),
    Stage("propose_test", READER + PROPOSALS, ("map_test",), ("test/proposals.csv",),
          _propose(TEST)),
    Stage("embed_test", EMBEDDING, ("train", "propose_test"), ("test/embeddings.npy",),
          _embed_test),
    Stage("discover_test", ("discovery",) + EMBEDDING, ("embed_test",), ("test/clusters.json",),
          _discover(TEST)),
)  # fmt: skip
FEWSHOT_STAGE = Stage("fewshot", ("fewshot",), ("discover", "embed_test"),
                      ("test/fewshot/coco_gt.json",), _fewshot)  # fmt: skip
EXPORT_STAGES = (
    Stage("export", ("objects",), ("discover",), ("objects.json",), _export("")),
    Stage("export_test", ("objects",), ("discover_test",), ("test/objects.json",),
          _export(TEST)),
    Stage("moved", ("objects", "mapping"), ("export", "export_test"), ("test/moved.json",),
          _moved),
)  # fmt: skip


def stages_for(with_test: bool, fewshot: bool) -> list[Stage]:
    """The stages of a run, in the order they run; the report last, after all of them."""
    if not with_test:
        stages = [*TRAIN_STAGES, EXPORT_STAGES[0]]
    else:
        stages = [*TRAIN_STAGES, *TEST_STAGES, *([FEWSHOT_STAGE] if fewshot else []),
                  *EXPORT_STAGES]  # fmt: skip
    report = Stage("report", ("reader",), tuple(s.name for s in stages), ("report.html",), _report)
    return [*stages, report]


def stage_names(with_test: bool = True) -> list[str]:
    return [s.name for s in stages_for(with_test, True)]


def run(
    train_seq: Path,
    out: Path,
    config: SsodConfig,
    test_seq: Path | None = None,
    from_stage: str | None = None,
    progress: Progress | None = None,
    only: Collection[str] | None = None,
    beside: bool = True,
) -> dict:
    """Every stage on ``train_seq`` (and ``test_seq``) into ``out``: {"stages": [(name, "ran" |
    "up to date", seconds)], "metrics": {"train": ..., "test": ...}, "out": out}.

    ``only`` names the stages this call may run (``ssod batch`` runs a run's stages as several
    tasks, some at once); the others are neither run nor listed. ``beside`` lets the test
    scan's stages run in a forked process beside the training scan's."""
    from perception.threads import use_torch_threads
    from tools.runs import read_metrics, start_run
    from tools.seqinfo import open_configured

    out = Path(out)
    paths = {"": Path(train_seq)} | ({TEST: Path(test_seq)} if test_seq else {})
    # Opened once, here: a bad sequence fails before any file is written.
    sequences = {folder: open_configured(path, config.reader) for folder, path in paths.items()}
    annotated = all(seq.has_annotations for seq in sequences.values())
    use_torch_threads(config.perception.embedding.threads)
    for folder, path in paths.items():
        start_run(out / folder, path)
    stages = stages_for(test_seq is not None, annotated)
    names = [s.name for s in stages]
    if only is not None and not set(only) <= set(names):
        raise InputError(out, f"no stage {sorted(set(only) - set(names))[0]!r} in this run")
    if from_stage is not None and from_stage not in names:
        raise InputError(out, f"no stage {from_stage!r} in this run: one of {', '.join(names)}")
    redo = set(names[names.index(from_stage) :]) if from_stage else set()
    record = read_stages(out)
    keys: dict[str, str] = {}
    dumped = keyed_config(config)
    for stage in stages:
        keys[stage.name] = stage_key(stage, dumped, paths, keys)
    mine = [s for s in stages if only is None or s.name in only]
    to_run = {s.name for s in mine if s.name in redo or not _fresh(s, out, record, keys)}
    done, beside_of, processes = [], {}, []
    outer = shared_cores()  # a batch task's share of the cores, None for all
    try:
        for stage in mine:
            if stage.name not in to_run:
                entry = record["stages"].get(stage.name, {})
                done.append((stage.name, "up to date", entry.get("seconds", 0.0)))
                continue
            started = time.perf_counter()
            if stage.name in beside_of:
                started -= beside_of.pop(stage.name).wait(stage.name)  # its own time, not wait
            else:
                resume = _mark_started(stage, out, keys)
                chain = [
                    s for s in mine if s.name in BESIDE.get(stage.name, ()) and s.name in to_run
                ]
                if chain and beside and (os.cpu_count() or 1) > 1:
                    resumes = [_mark_started(s, out, keys) for s in chain]
                    processes.append(Beside(chain, out, sequences, config, resumes))
                    beside_of.update({s.name: processes[-1] for s in chain})
                if progress:
                    progress(stage.name, 0, 1)
                share_cores(_share_beside(outer, processes))
                stage.run(out, sequences, config, resume, progress)
            if progress:
                progress(stage.name, 1, 1)
            seconds = time.perf_counter() - started
            with _locked_record(out) as now:
                now["stages"][stage.name] = {"key": keys[stage.name], "seconds": seconds}
                now["started"].pop(stage.name, None)
            done.append((stage.name, "ran", seconds))
    finally:
        share_cores(outer)
        for process in processes:
            process.stop()
    metrics = {"train": read_metrics(out)}
    if test_seq is not None:
        metrics["test"] = read_metrics(out / TEST)
    return {"stages": done, "metrics": metrics, "out": str(out)}


def _fresh(stage: Stage, out: Path, record: dict, keys: dict[str, str]) -> bool:
    """Whether the stage last finished with its present key and its outputs still exist."""
    entry = record["stages"].get(stage.name, {})
    return entry.get("key") == keys[stage.name] and all((out / p).exists() for p in stage.outputs)


def _mark_started(stage: Stage, out: Path, keys: dict[str, str]) -> bool:
    """Records the stage as started; returns whether a try with the same key was cut off."""
    with _locked_record(out) as record:
        resume = record["started"].get(stage.name) == keys[stage.name]
        record["started"][stage.name] = keys[stage.name]
        record["stages"].pop(stage.name, None)
    return resume


@contextmanager
def _locked_record(out: Path) -> Iterator[dict]:
    """``stages.json`` as it stands on disk, written back on leaving, under an exclusive lock:
    tasks of one run that finish at once (``ssod batch``) keep each other's entries."""
    import fcntl

    with open(out / STAGES_LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        record = read_stages(out)
        yield record
        _write_stages(out, record)


# Stages of the test scan that run, in order, in a second process beside a training-scan
# stage when they must run too (stage: the chain beside it). Pose estimation holds Open3D to
# one thread (mapping.pose_threads) and the object map is mostly one thread of Python: two such
# chains share the two cores; proposals, in worker processes, take the cores left to their
# process while the other chain runs (perception.frame_pool.share_cores).
BESIDE = {"map": ("map_test", "propose_test"), "export": ("export_test",)}


class Beside:
    """Stages run one after another in a forked process (no progress bars) that dies with its
    parent; ``wait(name)`` returns once that stage is done, with how long it ran before the
    call, or raises what it raised."""

    def __init__(self, stages: list[Stage], out: Path, sequences, config: SsodConfig,
                 resumes: list[bool]):  # fmt: skip
        import multiprocessing

        context = multiprocessing.get_context("fork")
        self._receive, send = context.Pipe(duplex=False)
        self._left = [s.name for s in stages]
        args = (send, stages, out, sequences, config, resumes, os.getpid())
        self._process = context.Process(target=_run_beside, args=args, daemon=True)
        self._process.start()
        send.close()

    def wait(self, name: str) -> float:
        called = time.perf_counter()
        try:
            got, ok, outcome = self._receive.recv()
        except EOFError:  # it died without a word: killed, or out of memory
            got, ok, outcome = name, False, RuntimeError(f"stage {name} ended without finishing")
        if got != name:
            raise RuntimeError(f"stage {got} finished where {name} was awaited")
        self._left.remove(name)
        if not ok or not self._left:
            self._process.join()
        if not ok:
            raise outcome
        return max(0.0, outcome - (time.perf_counter() - called))

    def alive(self) -> bool:
        return self._process.is_alive()

    def stop(self) -> None:
        if self._process.is_alive():
            self._process.kill()
        self._process.join()


def _share_beside(outer: int | None, processes: list[Beside]) -> int | None:
    """The cores a stage of this process may use: ``outer``'s (None: all), one fewer while a
    chain runs beside it (it has one)."""
    if not any(p.alive() for p in processes):
        return outer
    return max(1, (outer or available_cores()) - 1)


def _run_beside(send, stages, out, sequences, config, resumes, parent: int) -> None:
    import sys
    import traceback

    _die_with_parent(parent)
    share_cores(1)  # one core for the chain; the stages beside it have the rest
    # The parent's progress display owns the redirected streams: write past it.
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    for stage, resume in zip(stages, resumes):
        started = time.perf_counter()
        try:
            stage.run(out, sequences, config, resume, None)
            message = (stage.name, True, time.perf_counter() - started)
        except BaseException as error:  # handed to the parent, which raises it
            if hasattr(error, "add_note"):  # Python 3.11+: the child's traceback travels too
                error.add_note(f"in stage {stage.name}, beside:\n{traceback.format_exc()}")
            message = (stage.name, False, error)
        try:
            send.send(message)
        except Exception:  # an exception that does not pickle
            send.send((stage.name, False, RuntimeError(f"stage {stage.name}: {message[2]!r}")))
        if not message[1]:
            return


def _die_with_parent(parent: int) -> None:
    """Linux: SIGKILL this process when its parent dies (a killed run leaves no writer)."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the call
        os._exit(1)


# Fields that change how fast a stage runs, never what it writes: no stage's key holds them.
SPEED_ONLY = ("perception.proposals.workers", "mapping.pose_workers")


def keyed_config(config: SsodConfig) -> dict:
    """``config`` dumped without the ``SPEED_ONLY`` fields, for ``stage_key``."""
    dumped = config.model_dump(mode="json")
    for dotted in SPEED_ONLY:
        *sections, name = dotted.split(".")
        lookup(dumped, ".".join(sections)).pop(name, None)
    return dumped


def stage_key(stage: Stage, dumped: dict, sequences: dict, keys: dict[str, str]) -> str:
    """The hash a stage's outputs are made under: its sections of the ``dumped`` config, the
    sequences, and the keys of the stages it reads."""
    document = {
        "stage": stage.name,
        "sections": {dotted: lookup(dumped, dotted) for dotted in stage.sections},
        "sequences": {k: str(Path(v).resolve()) for k, v in sequences.items()},
        "after": [keys[a] for a in stage.after if a in keys],
    }
    return hashlib.sha256(json.dumps(document, sort_keys=True).encode()).hexdigest()[:16]


def read_stages(out: Path) -> dict:
    """The run's stages.json ({"stages": {name: {key, seconds}}, "started": {name: key}})."""
    path = Path(out) / STAGES_JSON
    if not path.is_file():
        return {"stages": {}, "started": {}}
    try:
        record = json.loads(path.read_text())
        record.setdefault("stages", {})
        record.setdefault("started", {})
        return record
    except (json.JSONDecodeError, AttributeError):
        raise InputError(
            path, "not a stages.json written by ssod run: remove it to rerun all"
        ) from None


def _write_stages(out: Path, record: dict) -> None:
    imageio.atomic_write_text(out / STAGES_JSON, json.dumps(record, indent=1))


def headline(metrics: dict) -> list[tuple[str, object]]:
    """The figures a run is judged by, (name, value), from the runs' metrics; absent ones
    (no annotations, no test scan) left out."""
    train, test = metrics.get("train", {}), metrics.get("test", {})
    rows = [
        ("ATE RMSE m (train scan)", lookup(train, "mapping.ate_rmse_m")),
        ("association precision", lookup(train, "association.precision")),
        ("association recall", lookup(train, "association.recall")),
        ("discovery precision", lookup(train, "discovery.precision")),
        ("discovery recall", lookup(train, "discovery.recall")),
        ("discovery precision, all instances", lookup(train, "discovery.precision_all_instances")),
        ("discovery recall, all instances", lookup(train, "discovery.recall_all_instances")),
        ("discovery clusters", lookup(train, "discovery.clusters")),
    ]
    for k in ("k1", "k3", "k5", "k10"):
        rows += [
            (f"SSOD-Dist mAP@0.5 {k}", lookup(test, f"ssod_dist.map50.{k}")),
            (f"supervised baseline {k}", lookup(test, f"baseline.supervised.map50.{k}")),
            (f"untrained NN {k}", lookup(test, f"baseline.untrained.map50.{k}")),
        ]
    found, seen = lookup(train, "objects.instances_found"), lookup(train, "objects.instances_seen8")
    rows += [
        ("SSOD-Cluster mAP@0.5", lookup(test, "ssod_cluster.map50")),
        ("SSOD-Cluster labels spent", lookup(test, "ssod_cluster.labels_spent")),
        ("objects (train scan)", lookup(train, "objects.count")),
        ("instances seen in >= 8 frames found", f"{found} / {seen}" if seen else None),
        ("object centroid error, median m", lookup(train, "objects.centroid_err_m_median")),
        ("moved: precision / recall", _pair(test, "moved.precision", "moved.recall")),
    ]
    return [(name, value) for name, value in rows if value is not None]


def _pair(metrics: dict, a: str, b: str) -> str | None:
    x, y = lookup(metrics, a), lookup(metrics, b)
    if x is None and y is None:
        return None
    return " / ".join("-" if v is None else f"{v:.3f}" for v in (x, y))
