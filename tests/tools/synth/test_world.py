"""The synthetic house: rooms, furniture, instances and their placement in two scans."""

from __future__ import annotations

import hashlib
import json
from collections import Counter

import numpy as np
import pytest

from tests.conftest import tiny_synth_config
from tools.config import SynthConfig
from tools.synth.objects import SHAPES
from tools.synth.world import build_world, generate_world, load_summary


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_world_is_a_furnished_house_with_many_instances(seed):
    world = build_world(SynthConfig(seed=seed))
    assert 2 <= len(world.house.rooms) <= 4
    assert len(world.house.doors) >= len(world.house.rooms) - 1
    assert len(world.instances) >= 30
    categories = Counter(i.category for i in world.instances)
    assert set(categories) == {"can", "bottle", "box", "soap", "other"}
    assert sum(i.alike_of is not None for i in world.instances) == 3
    assert len(world.house.supports) >= 2 * len(world.house.rooms)
    cfg = world.cfg
    assert (cfg.camera.width, cfg.camera.height) == (640, 480)
    assert cfg.trajectory.frames >= 300 and cfg.grid.frames >= 300


def test_instances_of_a_category_share_a_shape_and_differ_in_label():
    world = build_world(SynthConfig(seed=3))
    atlas = world.atlas.textures
    for category in SHAPES:
        labels = [atlas[i.label_texture] for i in world.instances if i.category == category]
        assert len(labels) >= 2
        for a in range(len(labels)):
            for b in range(a + 1, len(labels)):
                assert not np.array_equal(labels[a], labels[b])
    for inst in world.instances:
        assert inst.height_m == max(z + s[2] / 2 for _, s, z, _ in SHAPES[inst.category][0])
        # Textured, never flat colour: the label has structure at several scales.
        assert atlas[inst.label_texture].std() > 10


def test_objects_stand_on_furniture_without_interpenetrating():
    world = build_world(SynthConfig(seed=4))
    supports = world.house.supports
    radius = {i.instance_id: i.radius_m for i in world.instances}
    for placements in world.placements.values():
        assert set(placements) == {i.instance_id for i in world.instances}
        on = {}
        for p in placements.values():
            holders = [
                k
                for k, s in enumerate(supports)
                if s.x0 <= p.x <= s.x1 and s.y0 <= p.y <= s.y1 and s.z == p.z
            ]
            assert holders, f"instance {p.instance_id} floats"
            on.setdefault(holders[0], []).append(p)
        touching = 0
        for group in on.values():
            for a in range(len(group)):
                for b in range(a + 1, len(group)):
                    pa, pb = group[a], group[b]
                    gap = (
                        np.hypot(pa.x - pb.x, pa.y - pb.y)
                        - radius[pa.instance_id]
                        - radius[pb.instance_id]
                    )
                    assert gap >= -1e-9
                    touching += gap < 0.006
        assert touching >= 1  # clutter: some objects touch


def test_second_scan_moves_most_objects_and_keeps_some():
    world = build_world(SynthConfig(seed=5))
    one, two = world.placements[1], world.placements[2]
    moved = sum(one[i] != two[i] for i in one)
    assert 0.5 * len(one) <= moved < len(one)


def test_same_seed_same_world_other_seed_other_world():
    a, b = build_world(SynthConfig(seed=8)), build_world(SynthConfig(seed=8))
    assert a.placements == b.placements
    assert [r.x1 for r in a.house.rooms] == [r.x1 for r in b.house.rooms]
    c = build_world(SynthConfig(seed=9))
    assert a.placements != c.placements


def _digest(folder):
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_generation_is_deterministic_whatever_the_workers(tmp_path, tiny_world):
    cfg = tiny_synth_config()
    ticks = []
    generate_world(tmp_path / "again", cfg, progress=lambda *a: ticks.append(a), workers=1)
    assert _digest(tmp_path / "again") == _digest(tiny_world)
    # The fixture's world rendered its two scans in two processes: the same bytes.
    assert ("grid_2", cfg.grid.frames, cfg.grid.frames) in ticks


def test_world_folder_holds_both_layouts_and_the_3d_truth(tiny_world):
    for scene in ("trajectory_1", "grid_1", "trajectory_2", "grid_2"):
        folder = tiny_world / scene
        for name in (
            "annotations.json",
            "image_structs.mat",
            "cameras.txt",
            "rgb.txt",
            "depth.txt",
            "groundtruth.txt",
            "intrinsics.yaml",
            "box_visibility.json",
        ):
            assert (folder / name).is_file(), name
        jpgs = sorted((folder / "jpg_rgb").glob("*.jpg"))
        assert jpgs and all(len(p.stem) == 15 and p.stem.endswith("01") for p in jpgs)
        for p in jpgs:
            assert (folder / "high_res_depth" / f"{p.stem[:13]}03.png").is_file()
    record = json.loads((tiny_world / "world.json").read_text())
    assert set(record["placements"]) == {"1", "2"}
    assert len(record["placements"]["1"]) == len(record["instances"])
    names = (tiny_world / "instance_id_map.txt").read_text().split()
    assert len(names) == 2 * len(record["instances"])
    assert not list(tiny_world.parent.glob(".*partial"))


def test_load_summary_only_for_the_same_config(tiny_world):
    assert load_summary(tiny_world, tiny_synth_config()) is not None
    assert load_summary(tiny_world, tiny_synth_config(seed=6)) is None


def test_a_failing_render_worker_fails_the_world_and_leaves_nothing(tmp_path, monkeypatch):
    from mapping.errors import InputError
    from tools.synth import world as world_module

    real = world_module._render_scan

    def broken(world, partial, scan, progress, threads=None):
        if scan == 2:
            raise InputError(partial / f"grid_{scan}", "broken scan")
        return real(world, partial, scan, progress, threads)

    monkeypatch.setattr(world_module, "_render_scan", broken)  # forked workers inherit it
    with pytest.raises(InputError, match="broken scan"):
        generate_world(tmp_path / "w", tiny_synth_config(captures=["grid"]), workers=2)
    assert list(tmp_path.iterdir()) == []
