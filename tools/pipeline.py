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
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mapping import imageio
from mapping.errors import InputError
from tools.config import SsodConfig
from tools.runs import lookup

Progress = Callable[..., None]
STAGES_JSON = "stages.json"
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

    return fewshot(out, out / TEST, config, progress=progress)


def _export(folder: str):
    def run(out, sequences, config, resume, progress):
        from tools.objects_stage import object_map

        return object_map(out / folder, config, progress)

    return run


def _moved(out, sequences, config, resume, progress):
    from tools.mapping_stage import align_runs
    from tools.objects_stage import moved, read_objects

    if not all(read_objects(r)["poses"] == "gt" for r in (out, out / TEST)):
        align_runs(out, out / TEST)  # the two maps into one frame first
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
) -> dict:
    """Every stage on ``train_seq`` (and ``test_seq``) into ``out``: {"stages": [(name, "ran" |
    "up to date", seconds)], "metrics": {"train": ..., "test": ...}, "out": out}."""
    from tools.runs import read_metrics, start_run
    from tools.seqinfo import open_configured

    out = Path(out)
    paths = {"": Path(train_seq)} | ({TEST: Path(test_seq)} if test_seq else {})
    # Opened once, here: a bad sequence fails before any file is written.
    sequences = {folder: open_configured(path, config.reader) for folder, path in paths.items()}
    annotated = all(seq.has_annotations for seq in sequences.values())
    for folder, path in paths.items():
        start_run(out / folder, path)
    stages = stages_for(test_seq is not None, annotated)
    names = [s.name for s in stages]
    if from_stage is not None and from_stage not in names:
        raise InputError(out, f"no stage {from_stage!r} in this run: one of {', '.join(names)}")
    redo = set(names[names.index(from_stage) :]) if from_stage else set()
    record = _read_stages(out)
    keys: dict[str, str] = {}
    dumped = config.model_dump(mode="json")
    done = []
    for stage in stages:
        keys[stage.name] = stage_key(stage, dumped, paths, keys)
        entry = record["stages"].get(stage.name, {})
        fresh = entry.get("key") == keys[stage.name] and all(
            (out / p).exists() for p in stage.outputs
        )
        if fresh and stage.name not in redo:
            done.append((stage.name, "up to date", entry.get("seconds", 0.0)))
            continue
        resume = record["started"].get(stage.name) == keys[stage.name]
        record["started"][stage.name] = keys[stage.name]
        record["stages"].pop(stage.name, None)
        _write_stages(out, record)
        if progress:
            progress(stage.name, 0, 1)
        started = time.perf_counter()
        stage.run(out, sequences, config, resume, progress)
        seconds = time.perf_counter() - started
        record["stages"][stage.name] = {"key": keys[stage.name], "seconds": seconds}
        record["started"].pop(stage.name, None)
        _write_stages(out, record)
        done.append((stage.name, "ran", seconds))
    metrics = {"train": read_metrics(out)}
    if test_seq is not None:
        metrics["test"] = read_metrics(out / TEST)
    return {"stages": done, "metrics": metrics, "out": str(out)}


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


def _read_stages(out: Path) -> dict:
    path = out / STAGES_JSON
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
