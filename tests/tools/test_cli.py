"""The ``ssod`` command line, driven in-process through ``tools.cli.main``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import tiny_synth_config
from tools import cli
from tools.config import SsodConfig, validated

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def tiny_yaml(tmp_path) -> Path:
    """A --config file with the shared tiny world settings, one scan of one grid capture."""
    synth = tiny_synth_config(scans=1, captures=["grid"]).model_dump(mode="json")
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump({"synth": synth}))
    return path


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def flat(text: str) -> str:
    """``text`` with rich's line wrapping undone."""
    return " ".join(text.split())


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def frames_of(world: Path, scene: str) -> int:
    record = json.loads((world / "world.json").read_text())
    return next(s["frames"] for s in record["scenes"] if s["name"] == scene)


# --- help and usage ------------------------------------------------------------------------


def test_help_shows_the_examples_unwrapped(ssod):
    code, out, _ = ssod("--help")
    assert code == 0
    for command in ("config", "synth", "demo", "info", "bench"):
        assert command in out
    assert "Examples:" in out
    lines = out.splitlines()
    assert any("ssod demo" in s and "every stage, report.html" in s for s in lines), out
    assert any("ssod info rgbd_dataset_freiburg1_desk" in s and "--cy 255.3" in s for s in lines)


@pytest.mark.parametrize("command", ["config", "synth", "demo", "info", "bench"])
def test_every_command_has_help(ssod, command):
    code, out, _ = ssod(command, "--help")
    assert code == 0
    assert f"ssod {command}" in out


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["config", "--nope"], "No such option"),
        (["bogus"], "No such command"),
        (["info"], "Missing argument"),
        (["synth"], "Missing option"),
        (["info", ".", "--resize-width", "wide"], "Invalid value for '--resize-width'"),
    ],
)
def test_usage_errors_exit_2(ssod, args, says):
    code, out, err = ssod(*args)
    assert code == 2
    assert says in err
    assert "internal error" not in err and "Traceback" not in out + err


def test_no_arguments_shows_the_help(ssod):
    code, out, err = ssod()
    assert code == 2  # click's convention for no_args_is_help
    assert "Commands" in out + err


# --- config --------------------------------------------------------------------------------


def test_config_prints_yaml_that_validates(ssod):
    code, out, _ = ssod("config")
    assert code == 0
    assert validated(yaml.safe_load(out)) == SsodConfig()
    assert "# Everything in the world follows from this seed." in out


def test_config_resolves_the_config_file(ssod, tiny_yaml):
    code, out, _ = ssod("--config", tiny_yaml, "config")
    assert code == 0
    config = validated(yaml.safe_load(out))
    assert config.synth == tiny_synth_config(scans=1, captures=["grid"])


def test_config_out_writes_the_file(ssod, tmp_path):
    target = tmp_path / "my.yaml"
    code, out, _ = ssod("config", "--out", target)
    assert code == 0
    assert "wrote" in out
    assert validated(yaml.safe_load(target.read_text())) == SsodConfig()


def test_bad_config_is_one_error_line(ssod, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("synth:\n  seed: 1\n  bogus: 2\n")
    code, out, err = ssod("--config", bad, "config")
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"error: {bad}: synth.bogus")
    assert out == ""
    assert "Traceback" not in out + err


def test_invalid_yaml_config_names_the_line(ssod, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("synth:\n  seed: [1, 2\n")
    code, _, err = ssod("--config", bad, "config")
    assert code == 2
    assert one_line(err).startswith(f"error: {bad}:")
    assert "not valid YAML" in err


def test_missing_config_file(ssod, tmp_path):
    code, _, err = ssod("--config", tmp_path / "nope.yaml", "config")
    assert code == 2
    assert one_line(err) == f"error: {tmp_path / 'nope.yaml'}: config file does not exist"


# --- synth ---------------------------------------------------------------------------------


def test_synth_writes_a_world(ssod, tmp_path, tiny_yaml):
    out_dir = tmp_path / "world"
    code, out, _ = ssod("--config", tiny_yaml, "synth", "--out", out_dir)
    assert code == 0
    assert (out_dir / "world.json").is_file()
    assert (out_dir / "instance_id_map.txt").is_file()
    assert (out_dir / "grid_1" / "jpg_rgb").is_dir()
    assert not (out_dir / "trajectory_1").exists()
    assert not (tmp_path / ".world.partial").exists()
    assert "grid_1" in out and "seed 5" in flat(out)


def test_synth_flags_override_the_config(ssod, tmp_path, tiny_yaml):
    out_dir = tmp_path / "world"
    args = ["--config", tiny_yaml, "synth", "--out", out_dir, "--seed", "3", "--frames", "12"]
    code, _, _ = ssod(*args)
    assert code == 0
    record = json.loads((out_dir / "world.json").read_text())
    assert record["seed"] == 3
    assert record["config"]["grid"]["frames"] == 12
    assert frames_of(out_dir, "grid_1") == 12


def test_synth_bad_flag_value_is_an_input_error(ssod, tmp_path):
    code, _, err = ssod("synth", "--out", tmp_path / "w", "--rooms", "9")
    assert code == 2
    assert one_line(err).startswith("error: command line: synth.rooms_min")
    assert not (tmp_path / "w").exists()


def test_synth_refuses_a_non_empty_folder(ssod, tmp_path, tiny_yaml):
    taken = tmp_path / "taken"
    (taken / "sub").mkdir(parents=True)
    (taken / "keep.txt").write_text("mine")
    before = listing(taken)
    code, out, err = ssod("--config", tiny_yaml, "synth", "--out", taken)
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"error: {taken}: already exists")
    assert out == ""
    assert listing(taken) == before
    assert (taken / "keep.txt").read_text() == "mine"
    assert not (tmp_path / ".taken.partial").exists()


def _fail_on_third_frame(monkeypatch, error: BaseException) -> None:
    from tools.synth import world

    real = world.Renderer.render
    calls = []

    def render(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise error
        return real(self, *args, **kwargs)

    monkeypatch.setattr(world.Renderer, "render", render)


def test_failed_synth_leaves_no_folder(ssod, monkeypatch, tmp_path, tiny_yaml):
    _fail_on_third_frame(monkeypatch, RuntimeError("renderer died"))
    out_dir = tmp_path / "world"
    code, _, err = ssod("--config", tiny_yaml, "synth", "--out", out_dir)
    assert code == 1
    assert "RuntimeError: renderer died" in err and "--debug" in err
    assert not out_dir.exists()
    assert listing(tmp_path) == ["tiny.yaml"]  # no .world.partial either


def test_interrupted_synth_leaves_no_folder(ssod, monkeypatch, tmp_path, tiny_yaml):
    _fail_on_third_frame(monkeypatch, KeyboardInterrupt())
    code, _, err = ssod("--config", tiny_yaml, "synth", "--out", tmp_path / "world")
    assert code == 130
    assert "aborted" in err
    assert listing(tmp_path) == ["tiny.yaml"]


# --- demo ----------------------------------------------------------------------------------


@pytest.fixture
def demo_yaml(tmp_path) -> Path:
    """The perception tests' two-scan world and the quick pipeline settings, over the demo
    preset; the world's own poses (estimating them is the mapping and compare tests')."""
    from tests.conftest import perception_synth_config
    from tests.tools.conftest import QUICK

    config = yaml.safe_load(QUICK)
    config["mapping"]["poses"] = "gt"
    config["synth"] = perception_synth_config().model_dump(mode="json")
    path = tmp_path / "demo.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_demo_runs_every_stage_on_its_world_then_reuses_it(ssod, tmp_path, demo_yaml):
    out_dir = tmp_path / "demo"
    code, out, err = ssod("--config", demo_yaml, "demo", "--out", out_dir)
    assert code == 0, err
    assert (out_dir / "world" / "world.json").is_file()
    assert (out_dir / "run" / "report.html").is_file()
    assert (out_dir / "run" / "test" / "fewshot" / "coco_gt.json").is_file()
    text = flat(out)
    assert "ATE RMSE" in text and "SSOD-Dist mAP@0.5 k1" in text and "report.html" in text
    stamp = (out_dir / "world" / "world.json").stat().st_mtime_ns

    code, out, _ = ssod("--config", demo_yaml, "demo", "--out", out_dir)
    assert code == 0 and "up to date" in out and " ran " not in out
    assert (out_dir / "world" / "world.json").stat().st_mtime_ns == stamp


def test_demo_refuses_a_folder_holding_something_else(ssod, tmp_path, tiny_yaml, demo_yaml):
    out_dir = tmp_path / "demo"
    (out_dir / "world").mkdir(parents=True)
    (out_dir / "world" / "something").write_text("not a world")
    code, _, err = ssod("--config", demo_yaml, "demo", "--out", out_dir)
    assert code == 2
    assert "already exists" in one_line(err)
    code, _, err = ssod("--config", tiny_yaml, "demo", "--out", tmp_path / "d2")
    assert code == 2 and "needs two scans" in one_line(err)  # tiny_yaml has one scan


# --- info ----------------------------------------------------------------------------------


@pytest.mark.parametrize("scene", ["grid_1", "trajectory_1"])
def test_info_on_an_avd_scene(ssod, tiny_world, scene):
    code, out, _ = ssod("info", tiny_world / scene)
    assert code == 0
    text = flat(out)
    assert "format │ avd" in text
    assert f"frames │ {frames_of(tiny_world, scene)} " in text
    assert "160x120" in text


@pytest.mark.parametrize("scene", ["grid_1", "trajectory_1"])
def test_info_as_tum(ssod, tiny_world, scene):
    code, out, _ = ssod("info", tiny_world / scene, "--format", "tum")
    assert code == 0
    text = flat(out)
    assert "format │ tum" in text
    assert f"frames │ {frames_of(tiny_world, scene)} " in text


def test_info_resize_width(ssod, tiny_world):
    code, out, _ = ssod("info", tiny_world / "grid_1", "--resize-width", "80")
    assert code == 0
    assert "80x60" in out


def test_info_bad_format_value(ssod, tiny_world):
    code, _, err = ssod("info", tiny_world / "grid_1", "--format", "kitti")
    assert code == 2
    assert one_line(err).startswith("error: command line: reader.format")


def test_info_on_a_missing_path(ssod, tmp_path):
    missing = tmp_path / "nowhere"
    code, out, err = ssod("info", missing)
    assert code == 2
    assert one_line(err).startswith(f"error: {missing}: does not exist")
    assert "Traceback" not in out + err


def test_info_on_an_empty_folder(ssod, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = ssod("info", empty)
    assert code == 2
    assert one_line(err).startswith(f"error: {empty}: folder is empty")


# --- internal errors -----------------------------------------------------------------------


def _break_config(monkeypatch) -> None:
    def boom(*_args, **_kwargs):
        raise RuntimeError("boom\nwith a second line")

    monkeypatch.setattr(cli, "commented_yaml", boom)


def test_internal_error_is_one_line_and_exit_1(ssod, monkeypatch):
    _break_config(monkeypatch)
    code, out, err = ssod("config")
    assert code == 1
    line = one_line(err)
    assert line.startswith("internal error: RuntimeError: boom")
    assert "--debug" in line
    assert "Traceback" not in out + err


def test_debug_shows_the_traceback(ssod, monkeypatch):
    _break_config(monkeypatch)
    code, _, err = ssod("--debug", "config")
    assert code == 1
    assert "Traceback (most recent call last)" in err
    assert "RuntimeError: boom" in err


# --- entry points --------------------------------------------------------------------------


def test_module_entry_point():
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert "Examples:" in done.stdout


def test_console_script(tmp_path):
    script = Path(sys.executable).with_name("ssod")
    if not script.exists():
        pytest.skip("the ssod console script is not installed (pip install -e .)")
    done = subprocess.run(
        [str(script), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert "ssod synth --out" in done.stdout


def test_a_repeated_frame_is_a_warning_and_the_command_goes_on(tmp_path, ssod):
    from tests.mapping.builders import write_tum

    folder = write_tum(tmp_path / "seq", rgb_times=(0.0, 0.1, 0.1, 0.2))
    code, stdout, err = ssod("info", folder)
    assert code == 0, err
    assert one_line(err).startswith("warning: ") and "repeats line 4; frame dropped" in err
    assert "frames │ 3 " in flat(stdout)


def test_import_makes_a_robot_log_a_folder_every_command_reads(tmp_path, ssod):
    from rosbags.typesys import Stores

    from tests.mapping.test_rosbag import FRAMES, Messages, _write_ros1

    bag = tmp_path / "log.bag"
    _write_ros1(bag, Messages(Stores.ROS1_NOETIC))
    code, _, err = ssod("info", bag)
    assert code == 2 and "ssod import" in one_line(err)
    code, stdout, err = ssod("import", bag, "--out", tmp_path / "seq")
    assert code == 0, err
    assert f"{FRAMES} colour (/camera/color/image_raw)" in stdout
    code, stdout, err = ssod("info", tmp_path / "seq")
    assert code == 0 and "tum" in stdout, err
    code, _, err = ssod("import", bag, "--out", tmp_path / "seq")  # never over what exists
    assert code == 2 and "not empty" in one_line(err)


def test_a_stage_bar_closes_at_its_own_count_and_keeps_its_note():
    bar, tick = cli._progress_ticker()
    tick("map", 0, 1)  # the pipeline opens each stage's bar ...
    tick("map", 12, 30)  # ... the stage counts its frames ...
    tick("map", 30, 30, "loss 0.5")
    tick("map", 1, 1)  # ... and the pipeline closes it
    tick("export", 0, 1)  # a stage that counts nothing of its own
    tick("export", 1, 1)
    cli._stop(bar)
    shown = {t.description: (t.completed, t.total, t.fields["note"]) for t in bar.tasks}
    assert shown == {"map": (30, 30, "loss 0.5"), "export": (1, 1, "")}
