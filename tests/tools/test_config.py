"""The config tree: defaults, the commented YAML round trip, documentation, and its errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel, Field

from mapping.errors import InputError
from tools.config import (
    BENCH_PRESET,
    BENCH_QUICK_PRESET,
    DEMO_PRESET,
    SsodConfig,
    SynthConfig,
    commented_yaml,
    load_config,
    validated,
    with_overrides,
)
from tools.perception_stage import proposal_source, training_settings


def _write(tmp_path: Path, text: str, name: str = "cfg.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _undocumented(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Dotted paths of fields with no description; a section counts as documented by its
    docstring (which ``commented_yaml`` prints beside its key)."""
    missing = []
    for name, field in model.model_fields.items():
        where = f"{prefix}{name}"
        kind = field.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            if not (field.description or (kind.__doc__ or "").strip()):
                missing.append(where)
            missing += _undocumented(kind, f"{where}.")
        elif not (field.description or "").strip():
            missing.append(where)
    return missing


def test_defaults_validate():
    config = SsodConfig()
    assert validated({}) == config
    assert load_config(None) == config
    assert validated(config.model_dump(mode="json")) == config


def test_every_field_is_documented():
    assert _undocumented(SsodConfig) == []


def test_the_walk_sees_nested_fields():
    # Guards the test above against walking nothing.
    class Bare(BaseModel):
        documented: int = Field(0, description="Said.")
        undocumented: int = 0

    class Outer(BaseModel):
        """Has a docstring."""

        inner: Bare = Field(default_factory=Bare)
        plain: int = 1
        said: int = Field(2, description="Said.")

    assert _undocumented(Outer) == ["inner", "inner.undocumented", "plain"]


def test_commented_yaml_round_trips_the_defaults():
    text = commented_yaml(SsodConfig())
    data = yaml.safe_load(text)
    assert isinstance(data, dict)
    assert validated(data) == SsodConfig()


def test_commented_yaml_round_trips_a_changed_config():
    config = validated(
        {
            "reader": {"format": "tum", "resize_width": 320, "intrinsics_file": "cam/k.yaml"},
            "synth": {
                "seed": 11,
                "captures": ["grid"],
                "camera": {"model": "OPENCV", "distortion": [0.1, -0.02, 0.0, 0.0]},
            },
            "bench": {"seeds": [1, 2, 3], "out": "elsewhere/results.json"},
        }
    )
    assert validated(yaml.safe_load(commented_yaml(config))) == config


def test_commented_yaml_carries_every_description():
    text = commented_yaml(SsodConfig())
    for name, field in SynthConfig.model_fields.items():
        if field.description:
            assert f"# {field.description}" in text, name


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("bogus: 1\n", "bogus"),
        ("synth:\n  bogus: 1\n", "synth.bogus"),
        ("synth:\n  camera:\n    bogus: 1\n", "synth.camera.bogus"),
        ("reader:\n  resize-width: 80\n", "reader.resize-width"),
    ],
)
def test_unknown_keys_name_their_path(tmp_path, text, where):
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as err:
        load_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {where}: ")
    assert "not permitted" in message


@pytest.mark.parametrize(
    ("text", "where", "bound"),
    [
        ("synth:\n  instances: 0\n", "synth.instances", "greater than or equal to 1"),
        ("synth:\n  instances: 81\n", "synth.instances", "less than or equal to 80"),
        ("reader:\n  resize_width: -3\n", "reader.resize_width", "greater than 0"),
        ("synth:\n  grid:\n    headings: 0\n", "synth.grid.headings", "greater than or equal to 1"),
        ("synth:\n  moved_fraction: 1.5\n", "synth.moved_fraction", "less than or equal to 1"),
    ],
)
def test_out_of_range_values_say_the_bound(tmp_path, text, where, bound):
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as err:
        load_config(path)
    assert f"{where}: " in str(err.value)
    assert bound in str(err.value)


def test_wrong_choice_lists_the_allowed_values():
    with pytest.raises(InputError, match=r"reader\.format: .*'auto', 'tum' or 'avd'"):
        validated({"reader": {"format": "kitti"}})


def test_cross_field_checks(tmp_path):
    with pytest.raises(InputError, match=r"synth: rooms_min \(3\) exceeds rooms_max \(2\)$"):
        validated({"synth": {"rooms_min": 3, "rooms_max": 2}})
    with pytest.raises(InputError, match="unknown camera model 'FISHEYE9'"):
        validated({"synth": {"camera": {"model": "FISHEYE9"}}})


def test_few_shot_ks_resolve_sorted_and_once():
    fewshot = validated(
        {"fewshot": {"shots": [5, 1, 5], "untrained_shots": [5, 1], "supervised_shots": [5, 5]}}
    ).fewshot
    assert (fewshot.shots, fewshot.untrained_shots, fewshot.supervised_shots) == (
        [1, 5],
        [1, 5],
        [5],
    )
    assert validated({"fewshot": {"shots": [10, 1, 5, 3]}}) == validated({})
    assert validated({}).fewshot.supervised_shots is None


@pytest.mark.parametrize(
    ("fewshot", "problem"),
    [
        ({"shots": []}, r": fewshot: shots must be a non-empty list of k >= 1"),
        ({"shots": [0, 1]}, r": fewshot: shots must be a non-empty list of k >= 1"),
        (
            {"untrained_shots": [2]},
            r"untrained_shots \[2\] must be a subset of shots \[1, 3, 5, 10\]",
        ),
        (
            {"shots": [1], "untrained_shots": [], "supervised_shots": [1, 5]},
            r"supervised_shots \[1, 5\] must be a subset",
        ),
        ({"supervised_shots": []}, r"supervised_shots must name at least one k"),
    ],
)
def test_few_shot_baselines_take_ks_the_draws_have(fewshot, problem):
    # A baseline k outside shots was once skipped without a word.
    with pytest.raises(InputError, match=problem):
        validated({"fewshot": fewshot})
    assert validated({"fewshot": {"untrained_shots": []}}).fewshot.untrained_shots == []


def test_several_problems_report_the_first_and_count_the_rest():
    with pytest.raises(InputError, match=r"\(and 1 more\)$"):
        validated({"synth": {"instances": 0}, "reader": {"resize_width": -3}})


def test_invalid_yaml_gives_the_line(tmp_path):
    path = _write(tmp_path, "synth:\n  seed: 1\n  rooms_min: 2: 3\n")
    with pytest.raises(InputError) as err:
        load_config(path)
    assert err.value.line == 3
    assert str(err.value) == f"{path}:3: not valid YAML"


def test_missing_config_file(tmp_path):
    with pytest.raises(InputError, match="config file does not exist"):
        load_config(tmp_path / "nope.yaml")


def test_a_folder_is_not_a_config_file(tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        load_config(tmp_path)


def test_binary_config_file(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_bytes(b"\xff\xfe\x00synth")
    with pytest.raises(InputError, match="not a text file"):
        load_config(path)


def test_config_must_be_a_mapping(tmp_path):
    with pytest.raises(InputError, match="mapping of sections"):
        load_config(_write(tmp_path, "- synth\n- reader\n"))


def test_empty_file_means_the_defaults(tmp_path):
    assert load_config(_write(tmp_path, "# nothing set\n")) == SsodConfig()


def test_a_file_overrides_only_what_it_names(tmp_path):
    config = load_config(_write(tmp_path, "synth:\n  seed: 7\n  grid:\n    headings: 4\n"))
    assert config.synth.seed == 7
    assert config.synth.grid.headings == 4
    assert config.synth.grid.frames == SsodConfig().synth.grid.frames
    assert config.reader == SsodConfig().reader


def test_with_overrides_replaces_only_given_values():
    base = validated({"synth": {"seed": 3, "instances": 12}})
    changed = with_overrides(base, "synth", seed=9, instances=None, scans=1)
    assert (changed.synth.seed, changed.synth.instances, changed.synth.scans) == (9, 12, 1)
    assert changed.reader == base.reader and changed.bench == base.bench
    assert base.synth.seed == 3  # the original is left as it was
    assert with_overrides(base, "synth", seed=None) == base


def test_with_overrides_takes_nested_sections():
    grid = {**SsodConfig().synth.grid.model_dump(), "frames": 12}
    changed = with_overrides(SsodConfig(), "synth", grid=grid)
    assert changed.synth.grid.frames == 12


def test_with_overrides_takes_a_dotted_section():
    changed = with_overrides(SsodConfig(), "perception.proposals", source="gt", nms_iou=None)
    assert changed.perception.proposals.source == "gt"
    assert changed.perception.proposals.nms_iou == SsodConfig().perception.proposals.nms_iou
    with pytest.raises(InputError, match=r"perception\.proposals\.source"):
        with_overrides(SsodConfig(), "perception.proposals", source="sift")


def test_with_overrides_revalidates():
    with pytest.raises(InputError, match=r"^command line: synth\.instances: .*equal to 1"):
        with_overrides(SsodConfig(), "synth", instances=0)
    with pytest.raises(InputError, match=r"synth\.bogus"):
        with_overrides(SsodConfig(), "synth", bogus=1)


def test_the_bench_trains_as_a_user_does_and_its_quick_form_as_the_demo():
    default = SsodConfig().perception.embedding
    bench = load_config(None, BENCH_PRESET).perception.embedding
    assert (bench.steps, bench.lr_decay_every) == (default.steps, default.lr_decay_every)
    quick = load_config(None, BENCH_QUICK_PRESET)
    demo = load_config(None, DEMO_PRESET)
    assert quick.perception.embedding == demo.perception.embedding
    assert quick.perception.embedding.steps < default.steps
    full = load_config(None, BENCH_PRESET).fewshot
    assert full.draws > SsodConfig().fewshot.draws  # less draw noise in the figures
    assert quick.fewshot == demo.fewshot == full.model_copy(update={"draws": 2})  # ten minutes


def test_sections_are_frozen():
    with pytest.raises(ValueError):
        SsodConfig().synth.seed = 4  # type: ignore[misc]


@pytest.mark.parametrize("negatives", ["same_frame", "in_step", "miner"])
def test_the_configured_negatives_reach_the_trainer(negatives):
    config = with_overrides(load_config(None), "perception.embedding", negatives=negatives)
    assert training_settings(config.perception.embedding).negatives == negatives


@pytest.mark.parametrize("cut", [True, False])
def test_every_geometric_field_reaches_the_proposal_source(cut):
    config = with_overrides(SsodConfig(), "perception.proposals.geometric", cut_at_holes=cut)
    source = proposal_source(config.perception)
    for name, value in config.perception.proposals.geometric.model_dump().items():
        assert getattr(source, name) == (tuple(value) if isinstance(value, list) else value)
