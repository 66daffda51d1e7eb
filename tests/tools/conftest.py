"""What the command-line tests share: plain consoles and a way to run ``ssod``."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from rich.console import Console

from tools import cli


@pytest.fixture(autouse=True)
def plain_consoles(monkeypatch):
    # Plain text whatever pytest's capture mode, so assertions never meet colour codes.
    monkeypatch.setattr(cli, "console", Console(force_terminal=False, no_color=True, width=200))
    monkeypatch.setattr(cli, "errors", Console(stderr=True, force_terminal=False, no_color=True))


@pytest.fixture
def ssod(capsys):
    """``ssod(*args)`` -> (exit code, stdout, stderr) of ``ssod ARGS``."""

    def run(*args: str | Path) -> tuple[int, str, str]:
        with pytest.raises(SystemExit) as exited:
            cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return exited.value.code, out, err

    return run


@pytest.fixture(scope="session")
def quick_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "quick.yaml"
    path.write_text(
        "mapping:\n"
        "  tsdf: {voxel_size_m: 0.04, block_count: 4096}\n"
        "perception:\n"
        "  embedding: {steps: 6, checkpoint_every: 3, min_crops: 8, frames_per_step: 4,"
        " crop_px: 32, width: 8}\n"
    )
    return path


@pytest.fixture(scope="session")
def scans(perception_world, tmp_path_factory, quick_config):
    """Both scans mapped with their poses and carried through every perception stage."""
    runs = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "console", Console(force_terminal=False, width=200))
        for scan in ("1", "2"):
            out = runs / f"g{scan}"
            for args in (
                ("-c", quick_config, "map", perception_world / f"grid_{scan}", "--out", out,
                 "--poses", "gt"),
                ("propose", out),
                ("associate", out),
            ):  # fmt: skip
                with pytest.raises(SystemExit) as exited:
                    cli.main([str(a) for a in args])
                assert exited.value.code == 0, args
        for args in (
            ("-c", quick_config, "train", runs / "g1"),
            ("-c", quick_config, "embed", runs / "g1"),
            ("-c", quick_config, "embed", runs / "g2", "--model", runs / "g1" / "embedder.pt",
             "--gallery", runs / "g1"),
        ):  # fmt: skip
            with pytest.raises(SystemExit) as exited:
                cli.main([str(a) for a in args])
            assert exited.value.code == 0, args
    return runs


QUICK = (
    "mapping:\n"
    "  tsdf: {voxel_size_m: 0.04, block_count: 4096}\n"
    "perception:\n"
    "  embedding: {steps: 6, checkpoint_every: 3, min_crops: 8, frames_per_step: 4,"
    " crop_px: 32, width: 8}\n"
    "discovery: {min_members: 2, sweep: [0.02], tsne_points: 0, bandwidth: 0.02}\n"
    "fewshot: {shots: [1], draws: 1, untrained_shots: [1], supervised_steps: 3,"
    " supervised_batch: 8}\n"
    "objects: {min_points: 4, max_extent_m: 10.0}\n"
)


@pytest.fixture(scope="session")
def first_run(perception_world, tmp_path_factory):
    """``ssod run`` on both scans of the perception world with ``QUICK``: (root, config file,
    run folder, its arguments); ``root/reference`` is the run as it first came out."""
    root = tmp_path_factory.mktemp("pipeline")
    cfg = root / "quick.yaml"
    cfg.write_text(QUICK)
    run = root / "run"
    args = ["-c", cfg, "run", perception_world / "grid_1", "--test", perception_world / "grid_2",
            "--out", run, "--poses", "gt"]  # fmt: skip
    with pytest.raises(SystemExit) as exited:
        cli.main([str(a) for a in args])
    assert exited.value.code == 0
    shutil.copytree(run, root / "reference")  # as it first came out: later tests rerun parts
    return root, cfg, run, args


def run_files(folder: Path, *written_in: Path) -> dict[str, bytes]:
    """Every file of a run folder by relative path (images, maps and models too), the paths of
    the folders it was written in replaced, bookkeeping (what the stages took, not what they
    found) left out."""
    from tools.pipeline import STAGES_JSON, STAGES_LOCK
    from tools.runs import TIMINGS

    skip = {STAGES_JSON, STAGES_LOCK, TIMINGS}
    files = {}
    for path in sorted(Path(folder).rglob("*")):
        if path.is_file() and path.name not in skip:
            data = path.read_bytes()
            for where in written_in:
                data = data.replace(str(where).encode(), b"RUN")
            files[str(path.relative_to(folder))] = data
    return files
