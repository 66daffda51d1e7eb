"""A fuzzed YAML config: loaded, or one InputError line naming the file; never a traceback."""

from __future__ import annotations

import tempfile
from datetime import timedelta
from pathlib import Path

import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping.errors import InputError
from tools.config import SsodConfig, load_config

SECTIONS = list(SsodConfig.model_fields)
FIELDS = sorted({f for s in SECTIONS for f in getattr(SsodConfig.model_fields[s].annotation,
                                                       "model_fields", {})})  # fmt: skip
values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(10**12), 10**12), st.text(max_size=6),
              st.floats(allow_nan=True, allow_infinity=True)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.sampled_from(FIELDS), inner, max_size=4)),
    max_leaves=20,
)  # fmt: skip
trees = st.dictionaries(
    st.one_of(st.sampled_from(SECTIONS), st.text(max_size=6)),
    st.one_of(values, st.dictionaries(st.one_of(st.sampled_from(FIELDS), st.text(max_size=6)),
                                      values, max_size=5)),
    max_size=5,
)  # fmt: skip
texts = st.one_of(
    trees.map(lambda t: yaml.safe_dump(t, allow_unicode=True)),
    st.text(max_size=120),
    st.lists(st.sampled_from(["synth:", "  seed: -1", "mapping: 3", "  - a", "\t", "{", ": :",
                              "bench: {seeds: [1, x]}", "perception:", "  embedding:",
                              "    steps: 1e9", "&a [*a]", "!!python/object:os.system"]),
             max_size=8).map("\n".join),
)  # fmt: skip


@settings(max_examples=150, deadline=timedelta(seconds=5))
@given(texts)
def test_a_config_file_loads_or_says_why_in_one_line(text):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        path.write_text(text, encoding="utf-8")
        try:
            config = load_config(path)
        except InputError as err:
            message = str(err)
            assert "\n" not in message and message.startswith(str(path)), message
            return
    assert isinstance(config, SsodConfig)
