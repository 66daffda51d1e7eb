"""Shared fixtures: tiny synthetic worlds, generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.config import SynthConfig


def tiny_synth_config(**overrides) -> SynthConfig:
    """A world small enough to render in a second or two: 160x120, few frames and objects."""
    data = {
        "seed": 5,
        "rooms_min": 2,
        "rooms_max": 2,
        "instances": 10,
        "camera": {"width": 160, "height": 120, "fx": 131.25, "fy": 131.25},
        "trajectory": {"frames": 30},
        "grid": {"frames": 36, "headings": 12},
        "jpeg_quality": 98,
    }
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return SynthConfig.model_validate(data)


def exact_synth_config() -> SynthConfig:
    """The tiny world with one scan and no sensor noise: what is on disk is what was rendered."""
    return tiny_synth_config(
        scans=1,
        depth_noise={"enabled": False},
        colour_noise={"enabled": False},
        jpeg_quality=100,
    )


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A two-scan world (robot tour and grid scan per scan) written by ``generate_world``."""
    from tools.synth.world import generate_world

    out = tmp_path_factory.mktemp("worlds") / "tiny"
    generate_world(out, tiny_synth_config())
    return out


@pytest.fixture(scope="session")
def exact_world(tmp_path_factory) -> Path:
    """One scan without sensor noise, for checks of geometry against the renderer."""
    from tools.synth.world import generate_world

    out = tmp_path_factory.mktemp("worlds") / "exact"
    generate_world(out, exact_synth_config())
    return out


def perception_synth_config() -> SynthConfig:
    """Two grid scans of one room at 320x240: enough boxes over the size filter to score the
    perception stages, small enough to render in seconds."""
    return tiny_synth_config(
        seed=3,
        rooms_min=1,
        rooms_max=1,
        instances=8,
        captures=["grid"],
        camera={"width": 320, "height": 240, "fx": 262.5, "fy": 262.5},
        grid={"frames": 48, "headings": 12, "spacing_min_m": 0.3, "spacing_max_m": 0.5},
    )


@pytest.fixture(scope="session")
def perception_world(tmp_path_factory) -> Path:
    from tools.synth.world import generate_world

    out = tmp_path_factory.mktemp("worlds") / "perception"
    generate_world(out, perception_synth_config())
    return out


# pytest-xdist's workers (``-n auto`` in pyproject.toml): one per core this process may use, at
# most four (each worker builds the session's worlds and first runs again).
MOST_WORKERS = 4


def pytest_xdist_auto_num_workers(config) -> int:
    from perception.threads import available_cores

    return min(available_cores(), MOST_WORKERS)


def pytest_configure(config) -> None:
    # Each worker keeps to a core of its own: the stages size their threads and processes by
    # the cores they may use, and two workers each taking every core oversubscribe the machine
    # (the Faster R-CNN test's training ran 6x slower so).
    import os

    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if worker.startswith("gw") and count > 1 and hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) >= count:
            os.sched_setaffinity(0, {cores[int(worker[2:]) % len(cores)]})
