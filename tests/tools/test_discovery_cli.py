"""The discovery stages on run folders: discover, fewshot, detect, label, export, moved."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
import yaml

from perception.table import ProposalTable
from tools.config import load_config
from tools.fewshot_stage import load_detector, ssod_cluster
from tools.objects_stage import OBJECTS_SCHEMA
from tools.runs import run_sequence

QUICK = (
    # Six training steps leave the embeddings close together: a small bandwidth parts them.
    "discovery: {min_members: 2, sweep: [0.02], tsne_points: 0, bandwidth: 0.02}\n"
    "fewshot: {shots: [1, 2], draws: 2, untrained_shots: [1], supervised_steps: 3,"
    " supervised_batch: 8}\n"
    "objects: {min_points: 4, max_extent_m: 10.0}\n"
)


@pytest.fixture(scope="module")
def discovered(scans, tmp_path_factory, ssod_module):
    """Copies of both scans' runs, clustered, with the few-shot evaluation and object maps."""
    root = tmp_path_factory.mktemp("discovery")
    cfg = root / "quick.yaml"
    cfg.write_text(QUICK)
    for name in ("g1", "g2"):
        shutil.copytree(scans / name, root / name)
        assert ssod_module("-c", cfg, "discover", root / name)[0] == 0
    code, out, err = ssod_module("-c", cfg, "fewshot", root / "g1", root / "g2")
    assert code == 0, err
    for name in ("g1", "g2"):
        code, _, err = ssod_module("-c", cfg, "export", root / name)
        assert code == 0, err
    return root, cfg, out


@pytest.fixture(scope="module")
def ssod_module():
    from tools import cli

    def run(*args):
        with pytest.raises(SystemExit) as exited:
            cli.main([str(a) for a in args])
        return exited.value.code, "", ""

    return run


def test_fewshot_writes_coco_files_detectors_and_every_metric(discovered):
    root, _, _ = discovered
    out = root / "g2" / "fewshot"
    gt = json.loads((out / "coco_gt.json").read_text())
    assert gt["categories"] and gt["annotations"] and gt["images"]
    for name in ("ssod_dist_k1_d0", "ssod_dist_k2_d1", "untrained_k1_d0", "supervised_k2_d0",
                 "ssod_cluster"):  # fmt: skip
        found = json.loads((out / "detections" / f"{name}.json").read_text())
        assert found and {"image_id", "category_id", "bbox", "score"} <= set(found[0]), name
    for name in ("detector_dist.pt", "detector_cluster.pt", "fewshot_map.png"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((root / "g2" / "metrics.json").read_text())
    for k in ("k1", "k2"):
        assert 0.0 <= m["ssod_dist"]["map50"][k] <= 1.0
        assert 0.0 <= m["baseline"]["supervised"]["map50"][k] <= 1.0
    assert list(m["baseline"]["untrained"]["map50"]) == ["k1"]
    assert set(m["ssod_dist"]["per_category"]["k1"]) == {"can", "bottle", "box", "soap", "other"}
    c = m["ssod_cluster"]
    assert c["labels"] == "oracle" and c["labels_spent"] >= c["named"] >= 1
    assert 0.0 <= c["map50"] <= 1.0
    assert 1 <= c["discoverable"] <= m["fewshot"]["instances"]
    assert 0.0 <= c["map50_discoverable"] <= 1.0
    assert set(m["ssod_dist"]["map50_discoverable"]) == {"k1", "k2"}


def test_discoverable_instances_have_enough_proposals_in_the_training_scan():
    from perception.table import ProposalTable
    from tools.fewshot_stage import discoverable

    gt = np.array([3] * 8 + [5] * 7 + [0] * 4 + [9] * 8)
    table = ProposalTable(
        frame=np.zeros(len(gt), np.int64), name=np.array(["f"] * len(gt)),
        boxes_xyxy_px=np.zeros((len(gt), 4), np.float32), score=np.ones(len(gt), np.float32),
        gt_instance=gt, frames=1,
    )  # fmt: skip
    instances = {3: ("a", "can"), 5: ("b", "box"), 7: ("c", "box")}
    assert discoverable(table, instances, 8) == [3]  # 9 has enough but is not evaluated
    assert discoverable(table, instances, 7) == [3, 5]


def test_detect_applies_a_detector_to_a_sequence(ssod, discovered, perception_world, tmp_path):
    root, cfg, _ = discovered
    model = root / "g2" / "fewshot" / "detector_dist.pt"
    out = tmp_path / "det"
    code, stdout, err = ssod("-c", cfg, "detect", model, perception_world / "grid_2", "--out", out,
                             "--draw", "--min-score", "0")  # fmt: skip
    assert code == 0, err
    found = json.loads((out / "detections.json").read_text())
    images = json.loads((out / "images.json").read_text())
    assert found and {d["image_id"] for d in found} <= {i["id"] for i in images}
    assert len(list((out / "frames").glob("*.jpg"))) == len(images)
    assert "map50" in stdout and "ssod_dist" in stdout
    code, _, err = ssod("detect", root / "g1" / "embedder.pt", perception_world / "grid_2",
                        "--out", tmp_path / "bad")  # fmt: skip
    assert code == 2 and "not a detector" in err


def test_label_names_clusters_through_its_prompts(ssod, discovered, monkeypatch, tmp_path):
    root, cfg, _ = discovered
    run = tmp_path / "g1"
    shutil.copytree(root / "g1", run)
    clusters = json.loads((run / "clusters.json").read_text())["clusters"]
    assert len(clusters) >= 3
    monkeypatch.setattr("sys.stdin", io.StringIO("mug\n\nq\n"))
    code, stdout, err = ssod("-c", cfg, "label", run)
    assert code == 0, err
    first, second = clusters[0]["id"], clusters[1]["id"]
    labels = yaml.safe_load((run / "labels.yaml").read_text())
    assert labels == {"clusters": {first: "mug"}, "skipped": [second]}
    assert (run / "label_views" / f"cluster_{first:04d}.png").stat().st_size > 0
    # A rerun goes on from the first cluster not answered yet.
    monkeypatch.setattr("sys.stdin", io.StringIO("cup\n"))
    assert ssod("-c", cfg, "label", run, "--limit", "3")[0] == 0
    labels = yaml.safe_load((run / "labels.yaml").read_text())
    assert labels["clusters"] == {first: "mug", clusters[2]["id"]: "cup"}
    # SSOD-Cluster takes the names from the file: unknown names are classes never scored.
    test = tmp_path / "g2"
    shutil.copytree(root / "g2", test)
    assert ssod("-c", cfg, "fewshot", run, test)[0] == 0
    c = json.loads((test / "metrics.json").read_text())["ssod_cluster"]
    assert c["labels"].endswith("labels.yaml") and c["named"] == 2 and c["labels_spent"] == 3


def test_objects_json_follows_its_schema_and_the_files_exist(discovered):
    import jsonschema

    root, _, _ = discovered
    run = root / "g1"
    document = json.loads((run / "objects.json").read_text())
    jsonschema.validate(document, OBJECTS_SCHEMA)
    assert document["objects"] and document["poses"] == "gt"
    for o in document["objects"]:
        assert (run / o["ply"]).stat().st_size > 0
        assert np.all(np.array(o["aabb_min_m"]) <= np.array(o["centroid_m"]))
        assert o["views"] <= o["members"]
    assert (run / "object_map.ply").stat().st_size > 0
    m = json.loads((run / "metrics.json").read_text())["objects"]
    assert m["count"] == len(document["objects"]) and m["merged"] >= 0
    for stage in ("discovery_before_merge", "discovery_after_merge"):
        assert 0.0 <= m[stage]["precision"] <= 1.0
    assert m["centroid_err_m_median"] >= 0.0  # the world's instance_boxes.json is the truth


def test_moved_matches_the_two_object_maps(ssod, discovered):
    root, cfg, _ = discovered
    code, stdout, err = ssod("-c", cfg, "moved", root / "g1", root / "g2")
    assert code == 0, err
    record = json.loads((root / "g2" / "moved.json").read_text())
    statuses = {c["status"] for c in record["changes"]}
    assert statuses <= {"stayed", "moved", "missing", "new"}
    a = json.loads((root / "g1" / "objects.json").read_text())["objects"]
    assert sum(c["object_a"] is not None for c in record["changes"]) == len(a)
    assert np.allclose(record["T_A_B"], np.eye(4))  # both runs on ground-truth poses
    checked = [c["place_views"] for c in record["changes"] if c["place_views"] is not None]
    for seen in checked:
        assert set(seen) == {"on", "through", "looks", "look_distance"}
    for c in record["changes"]:  # what scan A showed at a move's new place, where it was asked
        assert c["arrival_views"] is None or (
            c["status"] == "moved" and set(c["arrival_views"]) == {"on", "through"}
        )
    assert (root / "g2" / "moved_map.ply").stat().st_size > 0
    m = json.loads((root / "g2" / "metrics.json").read_text())["moved"]
    assert sum(m[s] for s in ("stayed", "moved", "missing")) == len(a)


def test_the_looks_at_a_place_see_the_object_there_and_not_its_opposite(discovered):
    from discovery.moved import looks_unlike
    from tools.config import load_config
    from tools.objects_stage import _object_points, place_evidences, read_objects

    root, cfg, _ = discovered
    run, config = root / "g1", load_config(cfg)
    objects = read_objects(run)["objects"]
    points = {n: _object_points(run, o) for n, o in enumerate(objects)}
    emb = np.array([o["embedding"] for o in objects])
    asked = list(points)
    # Scan 1 against itself: every object still stands where it stood and looks like itself.
    same = place_evidences(run, points, asked, np.eye(4), config, emb)
    looked = [n for n in asked if same[n].look_distances]
    assert looked and not any(looks_unlike(same[n], 1, 1.2) for n in looked)
    assert all(same[n].on > same[n].through for n in looked)
    # Embeddings turned around: what stands there looks like something else.
    turned = place_evidences(run, points, asked, np.eye(4), config, -emb)
    assert all(looks_unlike(turned[n], 1, 1.2) for n in looked)


def test_an_object_arrived_where_scan_a_saw_nothing_and_not_where_it_stood(discovered):
    from discovery.moved import Change, PlaceEvidence, emptied, held
    from mapping.geometry import transform_points
    from tools.config import load_config, with_overrides
    from tools.objects_stage import _object_points, arrival_evidences, read_objects

    root, cfg, _ = discovered
    run, config = root / "g1", load_config(cfg)
    objects = read_objects(run)
    n = len(objects["objects"])
    # Each object matched to itself as if it had moved, its old place still held.
    found = [Change(i, i, "moved", 1.0) for i in range(n)]
    held_there = {i: PlaceEvidence(90, 10) for i in range(n)}

    def arrived(T_A_B, config=config):
        points_b = [transform_points(T_A_B, _object_points(run, o)) for o in objects["objects"]]
        seen = arrival_evidences(run, points_b, found, held_there, config)
        return {j for j, e in seen.items() if emptied(e, 0.2, 50)}, seen

    in_place, seen = arrived(np.eye(4))
    assert n and in_place == set() and sorted(seen) == list(range(n))
    assert sum(held(e, 0.5, 50) for e in seen.values()) >= n / 2
    lifted = np.eye(4)
    lifted[2, 3] = 0.5  # half a metre up (the world's z), into the air A's frames saw past
    assert len(arrived(lifted)[0]) >= n / 2
    unchecked = with_overrides(config, "objects", moved_arrival_share=0.0)
    assert arrived(lifted, unchecked) == (set(), {})


def test_stages_say_what_to_run_first(ssod, scans, tmp_path):
    run = tmp_path / "g1"
    shutil.copytree(scans / "g1", run)
    code, _, err = ssod("export", run)
    assert code == 2 and "clusters.json" in err and "ssod discover" in err
    code, _, err = ssod("label", run)
    assert code == 2 and "ssod discover" in err
    (run / "embedder.pt").unlink()
    code, _, err = ssod("fewshot", run, scans / "g2")
    assert code == 2 and "embedder.pt" in err
    code, _, err = ssod("moved", run, scans / "g2")
    assert code == 2 and "objects.json" in err
    assert not (run / "fewshot").exists() and not (run / "objects.json").exists()


def test_the_paper_detector_fine_tunes_faster_rcnn_and_detect_applies_it(
    ssod, discovered, perception_world, tmp_path
):
    root, _, _ = discovered
    cfg = tmp_path / "frcnn.yaml"
    cfg.write_text(QUICK.split("fewshot:")[0] + (
        "fewshot: {shots: [1], draws: 1, untrained_shots: [1], supervised: false,"
        " supervised_frcnn: true, cluster_detector: frcnn, frcnn_weights: random,"
        " frcnn_min_size: 64, frcnn_steps: 2, frcnn_proposals: 20}\n"
    ) + "objects:" + QUICK.split("objects:")[1])  # fmt: skip
    for name in ("g1", "g2"):
        shutil.copytree(root / name, tmp_path / name)
    shutil.rmtree(tmp_path / "g2" / "fewshot")
    code, stdout, err = ssod("-c", cfg, "fewshot", tmp_path / "g1", tmp_path / "g2")
    assert code == 0, err
    m = json.loads((tmp_path / "g2" / "metrics.json").read_text())
    assert set(m["baseline"]["supervised_frcnn"]["map50"]) == {"k1"}
    assert m["ssod_cluster"]["detector"] == "frcnn" and 0.0 <= m["ssod_cluster"]["map50"] <= 1.0
    assert "supervised Faster R-CNN" in stdout
    fewshot = tmp_path / "g2" / "fewshot"
    found = json.loads((fewshot / "detections" / "ssod_cluster.json").read_text())
    assert all(d["category_id"] > 0 for d in found)  # background is never a detection
    assert (fewshot / "detections" / "supervised_frcnn_k1_d0.json").is_file()
    out = tmp_path / "det"
    model = fewshot / "detector_cluster.pt"
    code, stdout, err = ssod("-c", cfg, "detect", model, perception_world / "grid_2", "--out", out,
                             "--draw", "--min-score", "0")  # fmt: skip
    assert code == 0, err
    images = json.loads((out / "images.json").read_text())
    assert "frcnn" in stdout and len(list((out / "frames").glob("*.jpg"))) == len(images)
    detections = json.loads((out / "detections.json").read_text())
    assert {d["image_id"] for d in detections} <= {i["id"] for i in images}


def test_scans_without_a_shared_instance_are_refused_by_fewshot_and_left_unscored_by_run(
    ssod, discovered, perception_world, tmp_path
):
    from tools.config import SsodConfig
    from tools.fewshot_stage import fewshot

    root, cfg, _ = discovered
    scene = tmp_path / "grid_2"  # the test scan with every box taken off
    shutil.copytree(perception_world / "grid_2", scene)
    shutil.copy(perception_world / "instance_id_map.txt", tmp_path)
    shutil.copy(perception_world / "instance_categories.txt", tmp_path)
    notes = json.loads((scene / "annotations.json").read_text())
    for note in notes.values():
        note["bounding_boxes"] = []
    (scene / "annotations.json").write_text(json.dumps(notes))
    (scene / "box_visibility.json").write_text(json.dumps({name: [] for name in notes}))
    test_run = tmp_path / "g2"
    shutil.copytree(root / "g2", test_run)
    shutil.rmtree(test_run / "fewshot")
    record = json.loads((test_run / "run.json").read_text())
    (test_run / "run.json").write_text(json.dumps(record | {"sequence": str(scene)}))

    code, _, err = ssod("-c", cfg, "fewshot", root / "g1", test_run)
    assert code == 2 and "no instance is annotated both here and in" in err
    assert not (test_run / "fewshot").exists()
    with pytest.warns(UserWarning, match="few-shot detection is not scored"):
        assert fewshot(root / "g1", test_run, SsodConfig(), unscored_ok=True) == {}
    m = json.loads((test_run / "metrics.json").read_text())
    assert m["fewshot"]["instances"] == 0 and "ssod_dist" not in m
    assert json.loads((test_run / "fewshot" / "coco_gt.json").read_text())["annotations"] == []


def test_look_alikes_standing_apart_are_discovered_as_separate_objects(discovered, tmp_path):
    # Every proposal given one embedding: appearance alone makes one cluster; the places part
    # it into the single-linkage components of the proposals' 3D centres.
    from discovery.places import split_by_place
    from perception.table import ProposalTable
    from tools.discovery_stage import discover, proposal_places, read_cluster_labels
    from tools.runs import run_sequence

    root, _, _ = discovered
    run = tmp_path / "g1"
    shutil.copytree(root / "g1", run)
    vectors = np.load(run / "embeddings.npy")
    np.save(run / "embeddings.npy", np.tile(vectors[:1], (len(vectors), 1)))
    # Fragments of places 0.1 m apart would join again at the default 0.2 m; every member of a
    # place stays (no parts left out).
    config = _with_discovery(
        tmp_path, place_radius_m=0.1, bandwidth=0.5, fragment_radius_m=0, part_inside=0
    )
    seq = run_sequence(run, config)
    table = ProposalTable.read(run / "proposals.csv", len(seq))
    places = proposal_places(run, seq, table, config.discovery)
    expected = split_by_place(np.zeros(len(table), int), places, 0.1)
    metrics = discover(run, config)
    assert metrics["clusters"] > 1 and metrics["fragment_radius_m"] == 0
    found = read_cluster_labels(run / "clusters.json", len(table))
    for c in range(found.max() + 1):  # each cluster is one whole place
        assert len(np.unique(expected[found == c])) == 1
        assert (found[expected == expected[found == c][0]] == c).all()
    appearance_only = _with_discovery(tmp_path, place_radius_m=0, bandwidth=0.5)
    assert discover(run, appearance_only)["clusters"] == 1
    # Joined, a cluster is one kept place or whole places too small to keep alone.
    joining = _with_discovery(
        tmp_path, place_radius_m=0.1, bandwidth=0.5, fragment_radius_m=0.3, part_inside=0
    )
    assert discover(run, joining)["fragment_radius_m"] == 0.3
    joined = read_cluster_labels(run / "clusters.json", len(table))
    sizes = np.bincount(expected)
    for c in range(joined.max() + 1):
        pieces = np.unique(expected[joined == c])
        assert len(pieces) == 1 or (sizes[pieces] < joining.discovery.min_members).all()
        assert all((joined[expected == p] == c).all() for p in pieces)
    assert (joined >= 0).sum() > (found >= 0).sum()  # some places too small alone were kept


def _with_discovery(folder, **fields):
    from tools.config import load_config

    document = yaml.safe_load(QUICK)
    document["discovery"].update(fields)
    path = folder / "discovery.yaml"
    path.write_text(yaml.safe_dump(document))
    return load_config(path)


def test_a_run_without_poses_is_clustered_by_appearance_alone_with_a_warning(tmp_path):
    from types import SimpleNamespace

    from tools.config import DiscoveryConfig
    from tools.discovery_stage import proposal_places

    unposed = SimpleNamespace(has_poses=False, path=tmp_path / "seq")
    with pytest.warns(UserWarning, match="no poses.*appearance alone"):
        assert proposal_places(tmp_path, unposed, None, DiscoveryConfig()) is None
    off = DiscoveryConfig(place_radius_m=0)
    assert proposal_places(tmp_path, unposed, None, off) is None  # no poses asked for


def test_the_default_cluster_detector_holds_every_named_member_and_background(discovered):
    from discovery.fewshot import BACKGROUND, NearestExamples

    root, cfg, _ = discovered
    cluster = json.loads((root / "g2" / "metrics.json").read_text())["ssod_cluster"]
    assert cluster["detector"] == "members"
    _, classifier, record = load_detector(root / "g2" / "fewshot" / "detector_cluster.pt")
    assert isinstance(classifier, NearestExamples)
    assert record["detector"] == "ssod_cluster_members" and record["method"] == "dist"
    _, _, record = load_detector(root / "g2" / "fewshot" / "detector_dist.pt")
    assert record["detector"] == "ssod_dist"
    config = load_config(cfg)
    seq = run_sequence(root / "g1", config)
    table = ProposalTable.read(root / "g1" / "proposals.csv", len(seq))
    target = ssod_cluster(root / "g1", seq, table, None, config.fewshot)["target"]
    rows = target >= 0
    assert BACKGROUND in target[rows] and (target > 0).any()
    assert classifier.labels.tolist() == target[rows].tolist()
    vectors = np.load(root / "g1" / "embeddings.npy")
    np.testing.assert_allclose(classifier.vectors, vectors[rows], rtol=1e-6)


def _fewshot_with_detector(ssod, discovered, folder, detector: str):
    """(config path, ssod_cluster metrics) of ``ssod fewshot`` on copies of the discovered runs
    in ``folder`` with ``fewshot.cluster_detector: detector``."""
    root, _, _ = discovered
    cfg = folder / f"{detector}.yaml"
    cfg.write_text(QUICK.replace("fewshot: {", f"fewshot: {{cluster_detector: {detector}, "))
    for name in ("g1", "g2"):
        shutil.copytree(root / name, folder / name)
    code, _, err = ssod("-c", cfg, "fewshot", folder / "g1", folder / "g2")
    assert code == 0, err
    cluster = json.loads((folder / "g2" / "metrics.json").read_text())["ssod_cluster"]
    assert cluster["detector"] == detector and 0.0 <= cluster["map50"] <= 1.0
    return cfg, cluster


def test_the_head_detector_is_saved_and_applied(ssod, discovered, perception_world, tmp_path):
    from discovery.fewshot import BACKGROUND, LinearHead

    cfg, _ = _fewshot_with_detector(ssod, discovered, tmp_path, "head")
    model = tmp_path / "g2" / "fewshot" / "detector_cluster.pt"
    _, classifier, _ = load_detector(model)
    assert isinstance(classifier, LinearHead) and BACKGROUND in classifier.classes.tolist()
    out = tmp_path / "det"
    code, _, err = ssod("-c", cfg, "detect", model, perception_world / "grid_2", "--out", out)
    assert code == 0, err
    assert json.loads((out / "detections.json").read_text())


def test_the_prototype_detector_holds_one_unit_mean_per_named_instance(ssod, discovered, tmp_path):
    cfg, cluster = _fewshot_with_detector(ssod, discovered, tmp_path, "prototypes")
    _, classifier, _ = load_detector(tmp_path / "g2" / "fewshot" / "detector_cluster.pt")
    assert len(classifier.labels) == len(set(classifier.labels)) <= cluster["named"]
    np.testing.assert_allclose(np.linalg.norm(classifier.vectors, axis=1), 1.0, rtol=1e-5)
    # Each prototype is the mean of its named cluster's members, as the oracle named them.
    config = load_config(cfg)
    seq = run_sequence(tmp_path / "g1", config)
    table = ProposalTable.read(tmp_path / "g1" / "proposals.csv", len(seq))
    target = ssod_cluster(tmp_path / "g1", seq, table, None, config.fewshot)["target"]
    vectors = np.load(tmp_path / "g1" / "embeddings.npy")
    # One prototype a named instance: two clusters the oracle gave one name share it.
    assert sorted(classifier.labels.tolist()) == sorted(set(target[target > 0].tolist()))
    for vector, label in zip(classifier.vectors, classifier.labels):
        mean = vectors[target == label].mean(axis=0)
        np.testing.assert_allclose(vector, mean / np.linalg.norm(mean), rtol=1e-5, atol=1e-6)


def test_fewshot_gives_each_draw_nested_examples_over_k(discovered, tmp_path, monkeypatch):
    """Every method of a draw takes its k boxes from one order of each instance's boxes: a
    draw's k = 1 examples are among its k = 2 ones."""
    import yaml

    from tools import fewshot_stage
    from tools.config import validated

    root, _, _ = discovered
    for name in ("g1", "g2"):
        shutil.copytree(root / name, tmp_path / name)
    made = []

    class Recorded(fewshot_stage.NearestExamples):
        def __init__(self, vectors, labels):
            super().__init__(vectors, labels)
            made.append({row.tobytes() for row in vectors})

    monkeypatch.setattr(fewshot_stage, "NearestExamples", Recorded)
    data = yaml.safe_load(QUICK)
    data["fewshot"] |= {"supervised": False, "untrained_shots": [1, 2]}
    fewshot_stage.fewshot(tmp_path / "g1", tmp_path / "g2", validated(data))
    # per k (1, 2) and draw (0, 1): SSOD-Dist's examples, then the untrained network's
    (d0, u0), (d1, u1), (e0, v0), (e1, v1) = zip(made[0:8:2], made[1:8:2])
    assert d0 <= e0 and d1 <= e1 and u0 <= v0 and u1 <= v1
    assert len(e0) > len(d0) and len(made) == 9  # the ninth: SSOD-Cluster's named members


def test_small_clusters_follow_the_kept_ones_and_only_naming_reads_them(discovered, tmp_path):
    from tools.discovery_stage import discover, read_cluster_labels, read_clusters

    root, _, _ = discovered
    run = tmp_path / "g1"
    shutil.copytree(root / "g1", run)
    config = _with_discovery(tmp_path, min_members=6, small_min_members=2)
    metrics = discover(run, config)
    doc = json.loads((run / "clusters.json").read_text())
    kept, small = doc["clusters"], doc["small"]
    assert small and doc["small_min_members"] == 2 and metrics["small_clusters"] == len(small)
    assert [c["id"] for c in kept + small] == list(range(len(kept) + len(small)))
    assert all(len(c["members"]) >= 6 for c in kept)
    sizes = [len(c["members"]) for c in small]
    assert sizes == sorted(sizes, reverse=True) and all(2 <= s < 6 for s in sizes)
    # Small clusters are no discovered objects: unclustered, scored and mapped as before.
    n = sum(1 for _ in open(run / "proposals.csv")) - 1
    assert sum(len(c["members"]) for c in kept) + doc["unclustered"] == n
    assert metrics["clusters"] == len(kept)
    assert (read_cluster_labels(run / "clusters.json", n) < len(kept)).all()
    every, _ = read_clusters(run / "clusters.json", n)
    assert every.max() == len(kept) + len(small) - 1
    off = _with_discovery(tmp_path, min_members=6, small_min_members=0)
    discover(run, off)
    assert json.loads((run / "clusters.json").read_text())["small"] == []


def test_small_clusters_are_none_where_every_cluster_was_kept():
    from tools.config import DiscoveryConfig
    from tools.discovery_stage import small_clusters

    cfg = DiscoveryConfig()  # min_members 8, small_min_members 2
    every = np.array([0] * 8 + [1] * 9 + [-1])
    kept = np.array([1] * 8 + [0] * 9 + [-1])
    assert small_clusters(every, kept, cfg).tolist() == kept.tolist()
    every = np.array([0] * 8 + [1] * 3 + [2])
    kept = np.array([0] * 8 + [-1] * 4)
    assert small_clusters(every, kept, cfg).tolist() == [0] * 8 + [1] * 3 + [-1]


def test_the_oracle_names_an_instance_whose_only_cluster_is_small(tmp_path):
    from types import SimpleNamespace

    from tools.config import FewshotConfig

    # Instance 7 (frames 0-2) has kept cluster 0; instance 9 (frames 3-5) only small cluster 1.
    frames = np.array([0, 1, 2, 3, 4, 5])
    table = ProposalTable(
        frame=frames, name=np.array([f"f{f}" for f in frames]),
        boxes_xyxy_px=np.tile(np.array([[10, 10, 60, 60]], np.float32), (6, 1)),
        score=np.ones(6, np.float32), gt_instance=np.array([7, 7, 7, 9, 9, 9]), frames=6,
    )  # fmt: skip

    def member(i):
        return {"proposal": i, "frame": int(frames[i]), "name": f"f{i}",
                "box_xyxy_px": [10.0, 10.0, 60.0, 60.0]}  # fmt: skip

    document = {"bandwidth": 0.25, "min_members": 3, "small_min_members": 2, "sequence": "",
                "unclustered": 3, "clusters": [{"id": 0, "members": [member(i) for i in range(3)]}],
                "small": [{"id": 1, "members": [member(i) for i in (3, 4)]}]}  # fmt: skip
    (tmp_path / "clusters.json").write_text(json.dumps(document))
    seq = SimpleNamespace(instances={})
    found = ssod_cluster(tmp_path, seq, table, None, FewshotConfig())
    assert found["target"][:5].tolist() == [7, 7, 7, 9, 9]
    assert found["named"] == 2 and found["named_small"] == 1 and found["spent"] == 2
    document.pop("small")  # a clusters.json written before small clusters were kept
    (tmp_path / "clusters.json").write_text(json.dumps(document))
    found = ssod_cluster(tmp_path, seq, table, None, FewshotConfig())
    assert found["named"] == 1 and found["named_small"] == 0


def test_label_asks_the_small_clusters_after_the_kept_ones(ssod, discovered, monkeypatch, tmp_path):
    root, cfg, _ = discovered
    run = tmp_path / "g1"
    shutil.copytree(root / "g1", run)
    doc = json.loads((run / "clusters.json").read_text())
    doc["small"] = [doc["clusters"].pop()]  # the smallest, its id after every kept one
    (run / "clusters.json").write_text(json.dumps(doc))
    kept = [c["id"] for c in doc["clusters"]]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n" * len(kept) + "jar\n"))
    assert ssod("-c", cfg, "label", run)[0] == 0
    labels = yaml.safe_load((run / "labels.yaml").read_text())
    assert labels == {"clusters": {doc["small"][0]["id"]: "jar"}, "skipped": kept}
