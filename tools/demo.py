"""``ssod demo``: the main job on the embedded default, the demo house.

``demo(OUT, config)`` generates the demo house (``DEMO_PRESET``'s seed) into ``OUT/world/``
(two scans, each a grid scan; kept and reused while the synth config is unchanged) and runs
``ssod run`` on it, scan 1 the training scan and scan 2 the test scan, poses estimated, into
``OUT/run/`` (report in ``OUT/run/report.html``). The config is ``DEMO_PRESET`` (fewer training
steps) under the user's ``--config``.
"""

from __future__ import annotations

import time
from pathlib import Path

from mapping.errors import InputError
from tools.config import SsodConfig

WORLD = "world"
RUN = "run"


def demo(out: Path, config: SsodConfig, progress=None) -> dict:
    """The world (generated once) and every stage on it; returns ``ssod run``'s result with
    ``world`` (its summary) and ``seconds``."""
    from tools import pipeline
    from tools.synth.world import generate_world, load_summary

    if config.synth.scans < 2:
        raise InputError("config", "synth.scans: the demo needs two scans (a training and a test)")
    started = time.perf_counter()
    world = Path(out) / WORLD
    summary = load_summary(world, config.synth) or generate_world(world, config.synth, progress)
    scans = [f"{config.synth.captures[0]}_{scan}" for scan in (1, 2)]
    result = pipeline.run(world / scans[0], Path(out) / RUN, config, test_seq=world / scans[1],
                          progress=progress)  # fmt: skip
    return result | {"world": summary, "seconds": time.perf_counter() - started}
