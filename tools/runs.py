"""The run folder: what names its sequence, the resolved config, and the merged metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

from mapping import imageio
from mapping.errors import InputError
from mapping.sequence import Sequence
from tools.config import SsodConfig
from tools.seqinfo import open_configured

RUN_JSON = "run.json"
METRICS = "metrics.json"
TIMINGS = "timings.json"  # speeds and durations, apart from the results
TIMING_SUFFIXES = ("fps", "_per_s", "seconds")


def start_run(out: Path, sequence: Path) -> None:
    """Create the run folder ``out`` and name the sequence it is about in ``run.json``; a run
    folder of another sequence is refused (its results would be mixed with the new ones)."""
    out = Path(out)
    refuse_other_sequence(out, sequence)
    out.mkdir(parents=True, exist_ok=True)
    record = {"sequence": str(Path(sequence).resolve())}
    imageio.atomic_write_text(out / RUN_JSON, json.dumps(record, indent=2))


def refuse_other_sequence(out: Path, sequence: Path) -> None:
    """An InputError where ``out`` is already the run folder of another sequence."""
    existing = named_sequence(Path(out) / RUN_JSON)
    if existing is not None and existing != str(Path(sequence).resolve()):
        raise InputError(out, f"already a run folder of {existing}: choose another folder")


def named_sequence(path: Path) -> str | None:
    """The sequence a ``run.json`` names (None where there is no such file)."""
    if not path.is_file():
        return None
    try:
        return str(json.loads(path.read_text())["sequence"])
    except (json.JSONDecodeError, KeyError, TypeError):
        raise InputError(path, "not a run.json written by ssod") from None


def run_sequence(run: Path, config: SsodConfig) -> Sequence:
    """The sequence ``run.json`` names, read with the config's reader options."""
    path = Path(run) / RUN_JSON
    if not path.is_file():
        raise InputError(
            run, "not a run folder (no run.json): run `ssod map` first or pass --sequence"
        )
    return open_configured(Path(named_sequence(path)), config.reader)


def write_config(run: Path, config: SsodConfig) -> None:
    """The resolved config of the stage that ran last, beside its results."""
    text = yaml.safe_dump(config.model_dump(mode="json"))
    imageio.atomic_write_text(Path(run) / "config.yaml", text)


def read_metrics(run: Path) -> dict:
    """The run's ``metrics.json`` ({} where there is none yet)."""
    return _read_sections(Path(run) / METRICS)


def _read_sections(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        sections = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise InputError(path, "not valid JSON") from None
    if not isinstance(sections, dict):
        raise InputError(path, "not a JSON object")
    return sections


def map_points(run: Path, at_most: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(points (n,3) m, colours (n,3) or (0,3)) of the run's ``map.ply``, a seeded sample of
    ``at_most`` of them; None without a map or with an empty one."""
    import open3d as o3d

    path = Path(run) / "map.ply"
    if not path.is_file():
        return None
    cloud = o3d.io.read_point_cloud(str(path))
    points, colours = np.asarray(cloud.points), np.asarray(cloud.colors)
    if len(points) == 0:
        return None
    pick = np.random.default_rng(0).permutation(len(points))[:at_most]
    return points[pick], colours[pick] if len(colours) else colours


def lookup(metrics: dict, dotted: str):
    """The value at ``dotted`` (``section.key...``) in nested ``metrics``, None where absent."""
    value = metrics
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def merge_metrics(run: Path, drop: tuple[str, ...] = (), **sections: dict) -> dict:
    """``metrics.json`` with ``sections`` replaced (their timings merged into
    ``timings.json``) and the sections named in ``drop`` taken out, written back atomically."""
    results, timings = split_timings(finite(sections))
    metrics = {k: v for k, v in read_metrics(run).items() if k not in drop}
    metrics.update(results)
    imageio.atomic_write_text(Path(run) / METRICS, json.dumps(metrics, indent=2))
    _merge_timings(run, timings)
    return metrics


def write_metrics(run: Path, metrics: dict) -> None:
    """``metrics.json`` and ``timings.json`` replaced by ``metrics``, split as ``split_timings``
    splits it."""
    results, timings = split_timings(finite(metrics))
    imageio.atomic_write_text(Path(run) / METRICS, json.dumps(results, indent=2))
    imageio.atomic_write_text(Path(run) / TIMINGS, json.dumps(timings, indent=2))


def split_timings(metrics: dict) -> tuple[dict, dict]:
    """(results, timings) of nested ``metrics``: the figures named as rates or durations
    (``*fps``, ``*_per_s``, ``*seconds``) go to the timings, so the results of the same inputs
    are the same bytes however fast the machine ran."""
    results, timings = {}, {}
    for key, value in metrics.items():
        if key.endswith(TIMING_SUFFIXES):
            timings[key] = value
        elif isinstance(value, dict):
            results[key], inner = split_timings(value)
            if inner:
                timings[key] = inner
        else:
            results[key] = value
    return results, timings


def read_timings(run: Path) -> dict:
    """The run's ``timings.json`` ({} where there is none yet)."""
    return _read_sections(Path(run) / TIMINGS)


def _merge_timings(run: Path, timings: dict) -> None:
    merged = read_timings(run)
    for section, values in timings.items():
        old = merged.get(section)
        merged[section] = {**old, **values} if isinstance(old, dict) else values
    imageio.atomic_write_text(Path(run) / TIMINGS, json.dumps(merged, indent=2))


def finite(value):
    """``value`` with NaN and infinities as None: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
