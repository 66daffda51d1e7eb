"""``ssod map``: a run folder with the trajectory, the fused map and the metrics."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np


def test_map_estimates_poses_and_writes_the_run_folder(ssod, exact_world, tmp_path):
    out = tmp_path / "run"
    code, stdout, _ = ssod("map", exact_world / "trajectory_1", "--out", out)
    assert code == 0, stdout
    for name in ("config.yaml", "trajectory.tum", "trajectory.kitti", "map.ply", "mesh.ply",
                 "trajectory.png", "metrics.json"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())["mapping"]
    for key in ("ate_rmse_m", "ate_pct_path", "path_length_m", "loops_accepted"):
        assert key in m
    # Speeds and durations stand apart, so the results of the same inputs are the same bytes.
    timings = json.loads((out / "timings.json").read_text())["mapping"]
    assert {"fps", "odometry_fps", "seconds"} <= set(timings) and "fps" not in m
    assert m["ate_rmse_m"] < 0.03
    lines = (out / "trajectory.tum").read_text().splitlines()
    assert m["frames"] == len([line for line in lines if not line.startswith("#")])
    assert "frames/s" in stdout


def test_map_with_ground_truth_poses(ssod, tiny_world, tmp_path):
    code, _, _ = ssod("map", tiny_world / "grid_1", "--out", tmp_path / "r", "--poses", "gt")
    assert code == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())["mapping"]
    assert m["mode"] == "gt" and m["ate_rmse_m"] == 0.0


def test_map_refuses_an_unknown_pose_mode(ssod, tiny_world, tmp_path):
    code, _, err = ssod("map", tiny_world / "grid_1", "--out", tmp_path / "r", "--poses", "x")
    assert code == 2 and err.strip().startswith("error:") and "poses" in err
    assert not (tmp_path / "r").exists()


def test_map_goes_on_over_frames_without_depth(ssod, exact_world, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(exact_world / "trajectory_1", scene)
    shutil.copy(exact_world / "instance_id_map.txt", tmp_path)
    depths = sorted((scene / "high_res_depth").glob("*.png"))
    for path in depths[10:13]:  # a gap of three frames with no depth at all
        cv2.imwrite(str(path), np.zeros_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    code, stdout, _ = ssod("map", scene, "--out", tmp_path / "r")
    assert code == 0, stdout
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())["mapping"]
    assert m["lost_frames"] >= 3
    assert m["ate_rmse_m"] < 0.1


def test_align_brings_scan_b_into_scan_a_within_2cm(ssod, tiny_world, tmp_path):
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    a, b = tmp_path / "a", tmp_path / "b"
    assert ssod("map", tiny_world / "grid_1", "--out", a, "--poses", "gt")[0] == 0
    assert ssod("map", tiny_world / "grid_2", "--out", b, "--poses", "gt")[0] == 0
    # Put scan B's map in a frame of its own, as an estimate from scratch would be.
    T_b_world = np.eye(4)
    T_b_world[:3, :3] = Rotation.from_euler("zyx", [25, 2, 0], degrees=True).as_matrix()
    T_b_world[:3, 3] = [0.8, -0.3, 0.05]
    cloud = o3d.io.read_point_cloud(str(b / "map.ply")).transform(T_b_world)
    o3d.io.write_point_cloud(str(b / "map.ply"), cloud)
    frame = json.loads((b / "map_frame.json").read_text())
    frame["T_world_map_gt"] = np.linalg.inv(T_b_world).tolist()
    (b / "map_frame.json").write_text(json.dumps(frame))
    code, stdout, _ = ssod("align", a, b)
    assert code == 0, stdout
    record = json.loads((b / "alignment.json").read_text())
    assert record == json.loads((a / "alignment.json").read_text())
    assert record["accepted"]
    assert record["error_translation_m"] < 0.02 and record["error_rotation_deg"] < 1.0


def test_align_needs_maps(ssod, tmp_path):
    (tmp_path / "a").mkdir()
    code, _, err = ssod("align", tmp_path / "a", tmp_path / "a")
    assert code == 2 and "map.ply" in err and "ssod map" in err


def test_map_on_two_frames_writes_valid_metrics_without_an_error_figure(
    ssod, exact_world, tmp_path
):
    from mapping.readers import open_sequence

    scene = tmp_path / "two"
    seq = open_sequence(exact_world / "trajectory_1", "tum")
    scene.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        lines = (exact_world / "trajectory_1" / name).read_text().splitlines()
        data = [line for line in lines if not line.startswith("#")][:2]
        (scene / name).write_text("\n".join(data) + "\n")
    shutil.copy(exact_world / "trajectory_1" / "intrinsics.yaml", scene)
    for sub in ("jpg_rgb", "high_res_depth"):
        (scene / sub).mkdir()
        for name in seq.names[:2]:
            for p in (exact_world / "trajectory_1" / sub).glob(f"{name[:13]}*"):
                shutil.copy(p, scene / sub / p.name)
    code, stdout, _ = ssod("map", scene, "--out", tmp_path / "r", "--format", "tum")
    assert code == 0, stdout
    text = (tmp_path / "r" / "metrics.json").read_text()
    assert "NaN" not in text
    assert json.loads(text)["mapping"].get("ate_rmse_m") is None


def test_align_refuses_a_voxel_of_zero(ssod, tmp_path):
    code, _, err = ssod("align", tmp_path, tmp_path, "--voxel", "0")
    assert code == 2 and "voxel" in err


def test_estimated_poses_and_maps_are_bit_identical_run_to_run(
    ssod, tiny_world, quick_config, tmp_path
):
    # Open3D's parallel ICP and odometry differ in the last bits from run to run unless it
    # runs on one thread (mapping.pose_threads = 1, the default).
    for scan in ("trajectory_1", "grid_1"):
        runs = [tmp_path / f"{scan}_{n}" for n in (1, 2)]
        for out in runs:
            assert ssod("-c", quick_config, "map", tiny_world / scan, "--out", out)[0] == 0
        for name in ("trajectory.tum", "map.ply", "mesh.ply"):
            assert (runs[0] / name).read_bytes() == (runs[1] / name).read_bytes(), (scan, name)


def test_threads_are_restored_after_a_pinned_block():
    import open3d as o3d

    from mapping.threads import open3d_threads

    before = o3d.utility.get_max_threads()
    with open3d_threads(1):
        assert o3d.utility.get_max_threads() == 1
    assert o3d.utility.get_max_threads() == before
