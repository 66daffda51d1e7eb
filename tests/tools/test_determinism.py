"""Every command that writes results gives the same bytes for the same inputs, seed and config
on the CPU: the stages run alone give the files ``ssod run`` gave, and a command run again
over its own outputs, once they are removed, writes them back byte for byte.

``ssod run`` against itself (killed and rerun) is in test_pipeline.py, ``ssod batch`` against
``ssod run`` in test_batch.py, ``ssod map`` twice in test_map_cli.py, ``ssod synth`` in
synth/test_world.py, ``ssod align``'s registration in mapping/test_align.py.
"""

from __future__ import annotations

import shutil

from tests.tools.conftest import run_files


def test_the_stages_run_alone_write_the_files_ssod_run_wrote(scans, first_run):
    # `scans` ran map, propose, associate, train and embed as commands of their own, with the
    # mapping and embedding settings of the first run's config and the same pose source.
    root, _, _, _ = first_run
    reference = root / "reference"
    alone = {
        "g1": ("trajectory.tum", "map.ply", "mesh.ply", "proposals.csv", "frame_pairs.csv",
               "pairs.csv", "embedder.pt", "embeddings.npy"),
        "g2": ("trajectory.tum", "map.ply", "proposals.csv", "embeddings.npy"),
    }  # fmt: skip
    for run, names in alone.items():
        theirs = reference if run == "g1" else reference / "test"
        for name in names:
            assert (scans / run / name).read_bytes() == (theirs / name).read_bytes(), (run, name)


# Each command (its arguments, RUN standing for the run folder) and the outputs it writes.
AGAIN = [
    (("discover", "RUN"), ("clusters.json", "cluster_montage.png", "discovery_pr.png")),
    (("discover", "RUN/test"),
     ("test/clusters.json", "test/cluster_montage.png", "test/discovery_pr.png")),
    (("fewshot", "RUN", "RUN/test"), ("test/fewshot",)),
    (("export", "RUN"), ("objects.json", "objects", "object_map.ply")),
    (("export", "RUN/test"), ("test/objects.json", "test/objects", "test/object_map.ply")),
    (("moved", "RUN", "RUN/test"), ("test/moved.json", "test/moved_map.ply")),
    (("report", "RUN"), ("report.html", "report")),
]  # fmt: skip


def test_each_later_command_writes_its_outputs_again_byte_for_byte(ssod, first_run, tmp_path):
    root, cfg, _, _ = first_run
    # The first run's config, its pose source included: each stage writes config.yaml again.
    gt = tmp_path / "gt.yaml"
    gt.write_text(cfg.read_text().replace("mapping:\n", "mapping:\n  poses: gt\n", 1))
    run = tmp_path / "run"
    shutil.copytree(root / "reference", run)
    want = run_files(root / "reference", root / "run")
    for args, outputs in AGAIN:
        for output in outputs:
            path = run / output
            assert path.exists(), output
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        code, _, err = ssod("-c", gt, *(a.replace("RUN", str(run)) for a in args))
        assert code == 0, (args, err)
    got = run_files(run, run, root / "run")  # what the copy holds unrewritten names the first
    assert sorted(got) == sorted(want)
    assert [name for name in want if got[name] != want[name]] == []


def test_detect_and_import_write_the_same_bytes_twice(ssod, first_run, perception_world, tmp_path):
    from rosbags.typesys import Stores

    from tests.mapping.test_rosbag import Messages, _write_ros1

    root, cfg, _, _ = first_run
    model = root / "reference" / "test" / "fewshot" / "detector_cluster.pt"
    bag = tmp_path / "log.bag"
    _write_ros1(bag, Messages(Stores.ROS1_NOETIC))
    for n in (1, 2):
        args = ("detect", model, perception_world / "grid_2", "--out", tmp_path / f"det{n}")
        assert ssod("-c", cfg, *args, "--draw")[0] == 0
        assert ssod("import", bag, "--out", tmp_path / f"seq{n}")[0] == 0
    for kind in ("det", "seq"):
        first, second = (
            run_files(tmp_path / f"{kind}{n}", tmp_path / f"{kind}{n}") for n in (1, 2)
        )
        assert len(first) >= 2 and first == second, kind
