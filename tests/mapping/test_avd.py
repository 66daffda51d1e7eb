from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from mapping.avd import depth_name, read_avd, read_cameras_txt, read_image_structs
from mapping.frame import Intrinsics, Neighbor
from tests.mapping.builders import (
    avd_entry,
    avd_name,
    colmap_rotation_translation,
    pose,
    raises_input_error,
    write_avd,
    write_image_structs,
)

SCALE = 437.25  # reconstruction units -> millimetres, deliberately far from 1 and 1000


def known_poses(n: int) -> list[np.ndarray]:
    return [pose(0.3 + 0.7 * k, xyz=(1.5 * k - 0.2, 0.1, -0.8 * k)) for k in range(n)]


def structs_for(poses) -> list:
    return [
        (f"{avd_name(k)}.jpg", *colmap_rotation_translation(T, SCALE)) for k, T in enumerate(poses)
    ]


def test_reads_frames_sorted_by_name(tmp_path):
    seq = read_avd(write_avd(tmp_path, n=3))
    assert seq.format == "avd" and len(seq) == 3
    assert seq.names == [avd_name(k) for k in range(3)]
    np.testing.assert_array_equal(seq.timestamps, [0.0, 1.0, 2.0])
    frame = seq.frame(2)
    assert frame.rgb.shape == (24, 32, 3)
    assert frame.depth_m[5, 5] == pytest.approx(1.5)  # millimetres
    assert seq.records[2].depth_path.name == f"{avd_name(2)[:13]}03.png"
    assert not seq.has_poses and not seq.has_annotations
    assert seq.adjacency == {0: (), 1: (), 2: ()}


def test_depth_name():
    assert depth_name("000110000010101.jpg") == "000110000010103.png"


def test_pose_conversion_round_trips(tmp_path):
    poses = known_poses(3)
    seq = read_avd(write_avd(tmp_path, n=3, structs=structs_for(poses), scale=SCALE))
    for k, T in enumerate(poses):
        np.testing.assert_allclose(seq.pose(k), T, atol=1e-9, rtol=0)
    np.testing.assert_allclose(seq.frame(1).T_world_cam, poses[1], atol=1e-9, rtol=0)


def test_mat_is_a_real_struct_array(tmp_path):
    path = tmp_path / "image_structs.mat"
    write_image_structs(path, structs_for(known_poses(2)), SCALE)
    mat = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    assert mat["image_structs"].shape == (2,)
    assert mat["image_structs"][1].image_name == f"{avd_name(1)}.jpg"
    assert float(mat["scale"]) == SCALE


def test_single_struct(tmp_path):
    (T,) = known_poses(1)
    seq = read_avd(write_avd(tmp_path, n=1, structs=structs_for([T]), scale=SCALE))
    np.testing.assert_allclose(seq.pose(0), T, atol=1e-9, rtol=0)


def test_world_position_matches_colmap(tmp_path):
    (T,) = known_poses(1)
    R, t = colmap_rotation_translation(T, SCALE)
    # AVD's world_pos = -R^T t is in reconstruction units; times scale/1000 it is the centre.
    np.testing.assert_allclose(-R.T @ t * SCALE / 1000.0, T[:3, 3], atol=1e-12)


def test_empty_rotation_or_translation_has_no_pose(tmp_path):
    poses = known_poses(3)
    structs = structs_for(poses)
    structs[0] = (structs[0][0], None, None)
    structs[2] = (structs[2][0], structs[2][1], None)
    seq = read_avd(write_avd(tmp_path, n=3, structs=structs, scale=SCALE))
    assert seq.pose(0) is None and seq.pose(2) is None
    np.testing.assert_allclose(seq.pose(1), poses[1], atol=1e-9)
    assert seq.has_poses


def test_image_missing_from_structs_has_no_pose(tmp_path):
    structs = structs_for(known_poses(2))
    seq = read_avd(write_avd(tmp_path, n=3, structs=structs, scale=SCALE))
    assert seq.pose(2) is None


def test_nan_R(tmp_path):
    structs = structs_for(known_poses(2))
    R = structs[1][1].copy()
    R[1, 1] = np.nan
    structs[1] = (structs[1][0], R, structs[1][2])
    folder = write_avd(tmp_path, n=2, structs=structs, scale=SCALE)
    with raises_input_error(folder / "image_structs.mat", match=f"image {avd_name(1)}.*NaN"):
        read_avd(folder)


def test_non_rotation_R(tmp_path):
    structs = structs_for(known_poses(2))
    structs[0] = (structs[0][0], structs[0][1] * 1.01, structs[0][2])
    folder = write_avd(tmp_path, n=2, structs=structs, scale=SCALE)
    with raises_input_error(folder / "image_structs.mat", match=f"image {avd_name(0)}.*rotation"):
        read_avd(folder)


def test_reflection_is_not_a_rotation(tmp_path):
    structs = structs_for(known_poses(1))
    structs[0] = (structs[0][0], -structs[0][1], structs[0][2])
    folder = write_avd(tmp_path, n=1, structs=structs, scale=SCALE)
    with raises_input_error(folder / "image_structs.mat", match="det"):
        read_avd(folder)


def test_unreadable_mat(tmp_path):
    folder = write_avd(tmp_path, n=1)
    (folder / "image_structs.mat").write_bytes(b"not a mat file" * 20)
    with raises_input_error(folder / "image_structs.mat", match="not a readable MATLAB file"):
        read_avd(folder)


def test_mat_without_scale(tmp_path):
    path = tmp_path / "image_structs.mat"
    scipy.io.savemat(path, {"image_structs": np.zeros((1, 1))})
    with raises_input_error(path, match="scale"):
        read_image_structs(path)


def test_move_pointers_become_adjacency(tmp_path):
    a, b, c = (f"{avd_name(k)}.jpg" for k in range(3))
    annotations = {
        a: avd_entry(rotate_cw=b, forward=c),
        b: avd_entry(rotate_ccw=a),
        c: avd_entry(backward=a),
    }
    seq = read_avd(write_avd(tmp_path, n=4, annotations=annotations))
    assert seq.has_annotations
    assert seq.adjacency[0] == (Neighbor(2, "forward"), Neighbor(1, "rotate_cw"))
    assert seq.adjacency[1] == (Neighbor(0, "rotate_ccw"),)
    assert seq.adjacency[2] == (Neighbor(0, "backward"),)
    assert seq.adjacency[3] == ()


def test_boxes_and_instances(tmp_path):
    folder = tmp_path / "Home_001_1"
    (tmp_path / "instance_id_map.txt").write_text("softsoap_gold 4\n")
    annotations = {f"{avd_name(1)}.jpg": avd_entry([(2, 3, 21, 17, 4, 2)])}
    seq = read_avd(write_avd(folder, n=2, annotations=annotations))
    assert seq.instances[4].category == "soap"
    (box,) = seq.boxes(1)
    assert box.box_xyxy_px == (2.0, 3.0, 22.0, 18.0)
    assert (box.instance_id, box.category, box.difficulty) == (4, "soap", 2)
    assert seq.frame(1).boxes == (box,)
    assert seq.boxes(0) == ()


def test_resize_scales_boxes(tmp_path):
    annotations = {f"{avd_name(0)}.jpg": avd_entry([(0, 0, 15, 11, 1, 1)])}
    seq = read_avd(write_avd(tmp_path, n=1, annotations=annotations), resize_width=16)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (16, 12)
    assert seq.boxes(0)[0].box_xyxy_px == pytest.approx((0.0, 0.0, 8.0, 6.0))
    assert seq.frame(0).rgb.shape == (12, 16, 3)


@pytest.mark.parametrize(
    ("line", "model", "intrinsics", "distortion"),
    [
        ("1 PINHOLE 32 24 30 31 16 12", "PINHOLE", (30, 31, 15.5, 11.5), ()),
        ("1 SIMPLE_PINHOLE 32 24 30 16 12", "SIMPLE_PINHOLE", (30, 30, 15.5, 11.5), ()),
        (
            "7 OPENCV 32 24 30 31 16 12 0.1 0.01 0.001 -0.002",
            "OPENCV",
            (30, 31, 15.5, 11.5),
            (0.1, 0.01, 0.001, -0.002),
        ),
        (
            "1 OPENCV_FISHEYE 32 24 30 31 16 12 0.1 0.01 0.001 0.0001",
            "OPENCV_FISHEYE",
            (30, 31, 15.5, 11.5),
            (0.1, 0.01, 0.001, 0.0001),
        ),
        (
            "1 SIMPLE_RADIAL 32 24 30 16 12 0.05",
            "SIMPLE_RADIAL",
            (30, 30, 15.5, 11.5),
            (0.05, 0.0, 0.0, 0.0),
        ),
    ],
)
def test_colmap_models_by_token(tmp_path, line, model, intrinsics, distortion):
    path = tmp_path / "cameras.txt"
    path.write_text(f"# Camera list\n# ID MODEL WIDTH HEIGHT PARAMS[]\n\n{line}\n")
    camera = read_cameras_txt(path)
    assert camera.model == model
    assert camera.intrinsics == Intrinsics(32, 24, *intrinsics)
    assert camera.distortion == pytest.approx(distortion)


def test_avd_home_001_camera(tmp_path):
    path = tmp_path / "cameras.txt"
    line = "1 OPENCV 1920 1080 1049.51 1092.28 927.269 545.76 0.382444 0.105826 0.00086 -0.00143"
    path.write_text(line + "\n")
    camera = read_cameras_txt(path)
    assert camera.intrinsics.cx == pytest.approx(926.769)
    assert camera.has_distortion and not camera.is_fisheye


def test_distorted_camera_is_undistorted_on_read(tmp_path):
    line = "1 OPENCV 32 24 30 30 16 12 0.2 0.0 0.0 0.0"
    seq = read_avd(write_avd(tmp_path, n=1, camera_line=line))
    frame = seq.frame(0)
    assert frame.rgb.shape == (24, 32, 3)
    assert frame.intrinsics == Intrinsics(32, 24, 30, 30, 15.5, 11.5)


# --- bad inputs -----------------------------------------------------------------------------


def test_missing_folder(tmp_path):
    with raises_input_error(tmp_path / "Home_009_9", match="does not exist"):
        read_avd(tmp_path / "Home_009_9")


def test_no_images(tmp_path):
    (tmp_path / "jpg_rgb").mkdir()
    with raises_input_error(tmp_path / "jpg_rgb", match="no .jpg"):
        read_avd(tmp_path)


def test_missing_depth(tmp_path):
    folder = write_avd(tmp_path, n=2)
    missing = folder / "high_res_depth" / f"{avd_name(1)[:13]}03.png"
    missing.unlink()
    with raises_input_error(missing, match=f"depth of {avd_name(1)}.jpg"):
        read_avd(folder)


def test_cameras_txt_without_camera_line(tmp_path):
    folder = write_avd(tmp_path, n=1, camera_line="# Number of cameras: 0")
    with raises_input_error(folder / "cameras.txt", match="no camera line"):
        read_avd(folder)


def test_missing_cameras_txt(tmp_path):
    folder = write_avd(tmp_path, n=1)
    (folder / "cameras.txt").unlink()
    with raises_input_error(folder / "cameras.txt", match="does not exist"):
        read_avd(folder)


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("1 FANCY 32 24 1 2 3 4", "unknown camera model 'FANCY'"),
        ("1 OPENCV 32 24 30 31 16 12 0.1", "takes 8 parameters, got 5"),
        ("1 PINHOLE 32", "ID MODEL WIDTH HEIGHT"),
        ("1 PINHOLE wide 24 30 30 16 12", "integers"),
    ],
)
def test_bad_camera_line(tmp_path, line, match):
    folder = write_avd(tmp_path, n=1, camera_line=line)
    with raises_input_error(folder / "cameras.txt", line=3, match=match):
        read_avd(folder)


def test_annotations_naming_a_missing_image(tmp_path):
    annotations = {f"{avd_name(0)}.jpg": avd_entry(), "000199999999901.jpg": avd_entry()}
    folder = write_avd(tmp_path, n=1, annotations=annotations)
    with raises_input_error(folder / "annotations.json", match="000199999999901.jpg"):
        read_avd(folder)


def test_pointer_to_a_missing_image(tmp_path):
    annotations = {f"{avd_name(0)}.jpg": avd_entry(forward="000199999999901.jpg")}
    folder = write_avd(tmp_path, n=1, annotations=annotations)
    with raises_input_error(folder / "annotations.json", match="forward points to 000199999999901"):
        read_avd(folder)


def test_malformed_box(tmp_path):
    annotations = {f"{avd_name(0)}.jpg": avd_entry([(0, 0, 10, 10, 1)])}
    folder = write_avd(tmp_path, n=1, annotations=annotations)
    with raises_input_error(folder / "annotations.json", match=f"{avd_name(0)}.jpg: box 0"):
        read_avd(folder)


def test_truncated_jpeg(tmp_path):
    folder = write_avd(tmp_path, n=1)
    path = folder / "jpg_rgb" / f"{avd_name(0)}.jpg"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with raises_input_error(path, match="truncated JPEG"):
        read_avd(folder).frame(0)
