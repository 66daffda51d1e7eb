"""The perception stages on run folders: propose, associate, train, embed."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_every_stage_writes_its_files_and_metrics(scans):
    g1, g2 = scans / "g1", scans / "g2"
    written = ("proposals.csv", "frame_pairs.csv", "pairs.csv", "embedder.pt", "run.json")
    for name in (*written, "training_curve.png", "checkpoints/last.pt", "embeddings.npy"):
        assert (g1 / name).is_file(), name
    m = json.loads((g1 / "metrics.json").read_text())
    assert m["mapping"]["mode"] == "gt"
    assert 0.0 <= m["proposals"]["recall_iou50"] <= 1.0 and m["proposals"]["gt_boxes"] > 0
    assert m["proposals"]["per_frame_max"] <= 100
    a = m["association"]
    assert a["pose_source"] == "gt" and a["pairs"] > 0
    assert 0.0 <= a["precision"] <= 1.0 and 0.0 <= a["recall"] <= 1.0
    assert m["embedding"]["steps"] == 6 and m["embedding"]["kind"] == "cnn"
    # Training keeps the pairs of object-like proposals: some, not all of a room's segments.
    assert 0 < m["embedding"]["pairs"] < m["embedding"]["pairs_associated"] == a["pairs"]
    rows = (g1 / "proposals.csv").read_text().splitlines()
    vectors = np.load(g1 / "embeddings.npy")
    assert vectors.shape == (len(rows) - 1, 128)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    e2 = json.loads((g2 / "metrics.json").read_text())["embedding"]
    assert 0.0 <= e2["retrieval_r1"] <= 1.0 and 0.0 <= e2["retrieval_r1_untrained"] <= 1.0
    assert 0 < e2["queries"] <= e2["queries_all"]
    for key in ("retrieval_r1_per_instance", "retrieval_r1_untrained_per_instance"):
        assert 0.0 <= e2[key] <= 1.0


def test_association_is_scored_per_pose_source(ssod, quick_config, tiny_world, tmp_path):
    out = tmp_path / "est"
    code, _, _ = ssod("-c", quick_config, "map", tiny_world / "trajectory_1", "--out", out,
                      "--poses", "refine")  # fmt: skip
    assert code == 0
    assert ssod("propose", out)[0] == 0
    code, stdout, _ = ssod("associate", out, "--rule", "paper")
    assert code == 0 and "paper" in stdout
    a = json.loads((out / "metrics.json").read_text())["association"]
    assert a["pose_source"] == "refine" and set(a["per_pose_source"]) == {"refine", "gt"}
    assert a["rule"] == "paper"
    assert all("false_pairs" in figures for figures in a["per_pose_source"].values())


def test_wrong_pairs_by_kind_add_up_to_association_precision(scans):
    a = json.loads((scans / "g1" / "metrics.json").read_text())["association"]
    figures = a["per_pose_source"]["gt"]
    assert figures["pairs_judged"] > 0 and figures["precision"] is not None
    wrong = round(figures["pairs_judged"] * (1 - figures["precision"]))
    assert sum(figures["false_pairs"].values()) == wrong


def test_training_resumes_from_its_checkpoint(ssod, scans, quick_config, tmp_path):
    import shutil

    run_dir = tmp_path / "g1"
    shutil.copytree(scans / "g1", run_dir)
    more = tmp_path / "more.yaml"
    more.write_text(quick_config.read_text().replace("steps: 6", "steps: 9"))
    code, _, _ = ssod("-c", more, "train", run_dir, "--resume")
    assert code == 0
    m = json.loads((run_dir / "metrics.json").read_text())["embedding"]
    assert m["steps"] == 9
    import torch

    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 9 and len(state["losses"]) == 9
    other = tmp_path / "other.yaml"
    other.write_text(more.read_text().replace("width: 8", "width: 12"))
    code, _, err = ssod("-c", other, "train", run_dir, "--resume")
    assert code == 2 and "other embedding settings" in err


def short_tum_copy(scene, out, frames: int):
    """The first ``frames`` frames of a synthetic scene as a TUM folder (images linked)."""
    out.mkdir()
    for name, folder in (("rgb", "jpg_rgb"), ("depth", "high_res_depth")):
        (out / name).symlink_to(scene / folder)
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        lines = (scene / name).read_text().splitlines()
        body = [x for x in lines if not x.startswith("#")][:frames]
        text = "\n".join(body).replace("jpg_rgb/", "rgb/").replace("high_res_depth/", "depth/")
        (out / name).write_text(text + "\n")
    (out / "intrinsics.yaml").write_text((scene / "intrinsics.yaml").read_text())
    return out


def test_the_paper_path_runs_with_random_weights(ssod, perception_world, tmp_path):
    sequence = short_tum_copy(perception_world / "grid_1", tmp_path / "short", 10)
    run_dir = tmp_path / "run"
    code, _, err = ssod("propose", run_dir, "--sequence", sequence, "--source", "gt")
    assert code == 0, err
    cfg = tmp_path / "frcnn.yaml"
    cfg.write_text(
        "perception:\n"
        "  proposals: {source: rpn, rpn_weights: random, rpn_min_size: 64, max_per_frame: 10}\n"
        "  embedding: {kind: frcnn, frcnn_weights: random, frcnn_min_size: 64, steps: 2,"
        " objects_only: false,"
        " min_crops: 8, frames_per_step: 3, max_triplets: 8}\n"
    )
    for stage in ("propose", "associate", "train", "embed"):
        code, stdout, err = ssod("-c", cfg, stage, run_dir)
        if stage == "train" and code == 2 and "no frame has" in err:
            pytest.skip("random RPN boxes gave no associated pair to train on")
        assert code == 0, (stage, stdout, err)
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["proposals"]["source"] == "rpn" and m["embedding"]["kind"] == "frcnn"


def test_stages_refuse_a_folder_that_is_not_a_run(ssod, tmp_path):
    code, _, err = ssod("propose", tmp_path)
    assert code == 2 and "run.json" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "run.json").write_text(json.dumps({"sequence": str(tmp_path)}))
    code, _, err = ssod("associate", tmp_path)
    assert code == 2 and err.startswith("error:")


def test_associate_needs_proposals_first(ssod, perception_world, tmp_path):
    code, _, _ = ssod("propose", tmp_path / "r", "--sequence", perception_world / "grid_1")
    assert code == 0
    (tmp_path / "r" / "proposals.csv").unlink()
    code, _, err = ssod("associate", tmp_path / "r")
    assert code == 2 and "proposals.csv" in err and "missing" in err


def test_a_corrupt_pairs_file_is_one_line(ssod, scans, tmp_path):
    import shutil

    run_dir = tmp_path / "g1"
    shutil.copytree(scans / "g1", run_dir)
    (run_dir / "pairs.csv").write_text("a,b,frame_a,frame_b,iou\n1,2,x\n")
    code, _, err = ssod("train", run_dir)
    assert code == 2 and "pairs.csv:2:" in err and len(err.strip().splitlines()) == 1


def test_a_run_folder_of_another_sequence_is_refused(ssod, perception_world, tmp_path):
    code, _, _ = ssod("propose", tmp_path / "r", "--sequence", perception_world / "grid_1")
    assert code == 0
    before = (tmp_path / "r" / "proposals.csv").read_text()
    code, _, err = ssod("propose", tmp_path / "r", "--sequence", perception_world / "grid_2")
    assert code == 2 and "already a run folder of" in err and "grid_1" in err
    assert (tmp_path / "r" / "proposals.csv").read_text() == before


def test_discover_writes_clusters_plots_and_scores(ssod, scans, tmp_path):
    import shutil

    run = tmp_path / "g1"
    shutil.copytree(scans / "g1", run)
    cfg = tmp_path / "d.yaml"
    cfg.write_text("discovery: {min_members: 2, sweep: [0.4, 0.8], tsne_points: 50}\n")
    code, stdout, err = ssod("-c", cfg, "discover", run, "--bandwidth", "0.8")
    assert code == 0, err
    assert "bandwidth sweep" in stdout
    doc = json.loads((run / "clusters.json").read_text())
    assert doc["bandwidth"] == 0.8 and doc["min_members"] == 2
    rows = (run / "proposals.csv").read_text().splitlines()[1:]
    sizes = [len(c["members"]) for c in doc["clusters"]]
    assert sizes == sorted(sizes, reverse=True) and all(s >= 2 for s in sizes)
    assert sum(sizes) + doc["unclustered"] == len(rows)
    for member in doc["clusters"][0]["members"]:
        assert int(rows[member["proposal"]].split(",")[0]) == member["frame"]
    # No kept cluster holds a part of another member's view of its frame.
    from discovery.parts import parts_dropped
    from tools.discovery_stage import read_cluster_labels

    labels = read_cluster_labels(run / "clusters.json", len(rows))
    frames = np.array([int(r.split(",")[0]) for r in rows])
    boxes = np.array([[float(v) for v in r.split(",")[2:6]] for r in rows])
    assert (parts_dropped(labels, frames, boxes) == labels).all()
    for name in ("cluster_montage.png", "discovery_pr.png", "tsne.png"):
        assert (run / name).stat().st_size > 0, name
    d = json.loads((run / "metrics.json").read_text())["discovery"]
    assert d["clusters"] == len(doc["clusters"]) and 0.0 <= d["precision"] <= 1.0
    assert [s["bandwidth"] for s in d["sweep"]] == [0.4, 0.8]
    # The parts are there to leave: kept, clusters hold some.
    kept_parts = tmp_path / "parts.yaml"
    kept_parts.write_text(cfg.read_text().replace("{min_members", "{part_inside: 0, min_members"))
    assert ssod("-c", kept_parts, "discover", run, "--bandwidth", "0.8")[0] == 0
    with_parts = read_cluster_labels(run / "clusters.json", len(rows))
    assert (parts_dropped(with_parts, frames, boxes) != with_parts).any()


def test_discover_without_embeddings_says_what_to_run(ssod, scans, tmp_path):
    import shutil

    run = tmp_path / "g1"
    shutil.copytree(scans / "g1", run)
    (run / "embeddings.npy").unlink()
    code, _, err = ssod("discover", run)
    assert code == 2 and "embeddings.npy" in err and "ssod embed" in err
    assert not (run / "clusters.json").exists()


def test_discover_can_cluster_only_object_like_proposals(ssod, scans, tmp_path):
    import shutil

    run = tmp_path / "g1"
    shutil.copytree(scans / "g1", run)
    cfg = tmp_path / "d.yaml"
    cfg.write_text("discovery: {objects_only: true, min_members: 1, sweep: [0.8]}\n")
    assert ssod("-c", cfg, "discover", run)[0] == 0
    d = json.loads((run / "metrics.json").read_text())["discovery"]
    assert d["objects_only"] is True and 0 < d["clustered"] < d["proposals"]
