from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping.errors import InputError
from mapping.frame import Intrinsics, Neighbor
from mapping.imageio import write_png
from mapping.tum import associate, read_groundtruth, read_tum
from tests.mapping.builders import (
    avd_entry,
    depth_image,
    pose,
    raises_input_error,
    rgb_image,
    tum_pose_line,
    write_lines,
    write_tum,
)


def analytic_pose(t: float) -> np.ndarray:
    """Constant velocity and spin about a fixed axis: what slerp + lerp reproduce exactly."""
    return pose(angle_rad=0.4 + 1.3 * t, xyz=(0.5 + 2.0 * t, -1.0 * t, 0.25 + 0.5 * t))


def test_reads_frames_in_rgb_order(tmp_path):
    seq = read_tum(write_tum(tmp_path, rgb_times=(0.0, 0.1, 0.2)))
    assert seq.format == "tum" and len(seq) == 3
    np.testing.assert_array_equal(seq.timestamps, [0.0, 0.1, 0.2])
    assert seq.names == ["0.000000", "0.100000", "0.200000"]
    frame = seq.frame(1)
    assert frame.rgb.shape == (24, 32, 3) and frame.depth_m.dtype == np.float32
    np.testing.assert_array_equal(frame.rgb, rgb_image(seed=1))
    assert frame.depth_m[5, 5] == pytest.approx(1.0)  # 5000 units at the default 5000 per metre
    assert frame.depth_m[0, 0] == 0.0
    assert not seq.has_poses and frame.T_world_cam is None
    assert not seq.has_annotations


def test_a_list_out_of_time_order_is_refused(tmp_path):
    # A log whose clock runs backwards is a broken log: said, not silently sorted.
    folder = write_tum(tmp_path, rgb_times=(0.2, 0.0, 0.1))
    with raises_input_error(folder / "rgb.txt", line=4, match="earlier than line 3's 0.200000"):
        read_tum(folder)


def test_a_repeated_frame_is_dropped_with_a_warning_naming_its_line(tmp_path):
    from mapping.errors import InputWarning

    folder = write_tum(tmp_path, rgb_times=(0.0, 0.1, 0.1, 0.2))
    with pytest.warns(InputWarning, match=r"rgb.txt:5: timestamp 0.1 repeats line 4"):
        seq = read_tum(folder)
    assert seq.names == ["0.000000", "0.100000", "0.200000"]


def test_video_adjacency(tmp_path):
    seq = read_tum(write_tum(tmp_path))
    assert seq.adjacency[0] == (Neighbor(1, "next"),)
    assert seq.adjacency[2] == (Neighbor(3, "next"), Neighbor(1, "previous"))


def test_association_with_offset_depth_timestamps(tmp_path):
    rgb = (0.0, 0.033, 0.066, 0.1)
    seq = read_tum(write_tum(tmp_path, rgb_times=rgb, depth_times=[t + 0.012 for t in rgb]))
    assert len(seq) == 4
    assert [r.depth_path.name for r in seq.records] == [f"{t + 0.012:.6f}.png" for t in rgb]


def test_association_respects_the_tolerance(tmp_path):
    folder = write_tum(tmp_path, rgb_times=(0.0, 1.0, 2.0), depth_times=(0.015, 1.03, 2.0))
    assert len(read_tum(folder)) == 2  # 1.0 vs 1.03 is beyond 0.02 s
    assert len(read_tum(folder, association_tolerance_s=0.05)) == 3
    assert len(read_tum(folder, association_tolerance_s=0.001)) == 1


def test_association_is_one_to_one_and_greedy():
    # Depth 0.01 is nearer rgb 0.015 than rgb 0.0: it goes there, rgb 0.0 pairs with nothing.
    assert associate(np.array([0.0, 0.015]), np.array([0.01]), 0.02) == [(1, 0)]
    # Two depths near one rgb: the closer wins, the other stays unpaired.
    assert associate(np.array([1.0]), np.array([1.012, 0.995]), 0.02) == [(0, 1)]
    pairs = associate(np.array([0.0, 0.03, 0.06]), np.array([0.01, 0.02, 0.05, 0.07]), 0.02)
    assert pairs == [(0, 0), (1, 1), (2, 2)]
    assert len({j for _, j in pairs}) == len(pairs)


times = st.lists(st.floats(0.0, 2.0, allow_nan=False), min_size=0, max_size=30)


@settings(max_examples=200, deadline=None)
@given(first=times, second=times, tolerance=st.floats(0.001, 0.2))
def test_association_properties(first, second, tolerance):
    first_s, second_s = np.array(first), np.array(second)
    pairs = associate(first_s, second_s, tolerance)
    assert len({i for i, _ in pairs}) == len(pairs) == len({j for _, j in pairs})
    assert all(abs(first_s[i] - second_s[j]) <= tolerance for i, j in pairs)
    assert [first_s[i] for i, _ in pairs] == sorted(first_s[i] for i, _ in pairs)
    # Greedy leaves no pair that could still be added.
    free_first = set(range(len(first))) - {i for i, _ in pairs}
    free_second = set(range(len(second))) - {j for _, j in pairs}
    assert not any(
        abs(first_s[i] - second_s[j]) <= tolerance for i in free_first for j in free_second
    )


def test_groundtruth_is_interpolated_to_rgb_times(tmp_path):
    gt_times = (0.0, 0.5, 1.0, 1.5)
    groundtruth = [(t, analytic_pose(t)) for t in gt_times]
    rgb_times = (-0.1, 0.0, 0.2, 0.77, 1.5, 1.6)
    seq = read_tum(write_tum(tmp_path, rgb_times=rgb_times, groundtruth=groundtruth))
    for k, t in enumerate(rgb_times):
        got = seq.pose(k)
        if t < 0.0 or t > 1.5:
            assert got is None, t
        else:
            np.testing.assert_allclose(got, analytic_pose(t), atol=1e-9, rtol=0)
    assert seq.has_poses
    np.testing.assert_allclose(seq.frame(2).T_world_cam, analytic_pose(0.2), atol=1e-9)


def test_groundtruth_is_sorted_by_time(tmp_path):
    path = tmp_path / "groundtruth.txt"
    write_lines(path, [tum_pose_line(t, analytic_pose(t)) for t in (1.0, 0.0, 0.5)])
    times, poses = read_groundtruth(path)
    np.testing.assert_array_equal(times, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(poses[1], analytic_pose(0.5), atol=1e-12)


def test_default_intrinsics_and_size_from_image(tmp_path):
    seq = read_tum(write_tum(tmp_path))
    assert seq.intrinsics == Intrinsics(32, 24, 525.0, 525.0, 319.5, 239.5)
    assert seq.camera.model == "PINHOLE"


def test_intrinsics_file_and_override(tmp_path):
    intrinsics = {"fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5, "depth_factor": 1000}
    folder = write_tum(tmp_path, intrinsics=intrinsics)
    seq = read_tum(folder)
    assert seq.intrinsics == Intrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)
    assert seq.frame(0).depth_m[5, 5] == pytest.approx(5.0)
    seq = read_tum(folder, intrinsics_override={"fx": 40.0, "cy": None}, depth_factor=5000)
    assert seq.intrinsics == Intrinsics(32, 24, 40.0, 31.0, 15.5, 11.5)
    assert seq.frame(0).depth_m[5, 5] == pytest.approx(1.0)


def test_intrinsics_path_json(tmp_path):
    folder = write_tum(tmp_path / "seq")
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"fx": 20, "fy": 20, "cx": 16, "cy": 12, "width": 32, "height": 24}))
    assert read_tum(folder, intrinsics_path=path).intrinsics == Intrinsics(32, 24, 20, 20, 16, 12)


def test_intrinsics_with_distortion_are_undistorted(tmp_path):
    intrinsics = {"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "distortion": [0.1, 0, 0, 0]}
    seq = read_tum(write_tum(tmp_path, intrinsics=intrinsics))
    assert seq.camera.model == "OPENCV" and seq.camera.distortion == (0.1, 0.0, 0.0, 0.0)
    assert seq.frame(0).rgb.shape == (24, 32, 3)


def test_five_distortion_coefficients_are_full_opencv(tmp_path):
    intrinsics = {"fx": 30, "fy": 30, "cx": 15.5, "cy": 11.5, "distortion": [0.1, 0, 0, 0, 0.01]}
    seq = read_tum(write_tum(tmp_path, intrinsics=intrinsics))
    assert seq.camera.model == "FULL_OPENCV" and len(seq.camera.distortion) == 8


def test_resize_scales_intrinsics_images_and_boxes(tmp_path):
    intrinsics = {"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5}
    annotations = {"0.000000.png": avd_entry([(8, 4, 23, 19, 1, 1)])}
    folder = write_tum(tmp_path, intrinsics=intrinsics, annotations=annotations)
    seq = read_tum(folder, resize_width=16)
    assert seq.intrinsics == Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5).resized(16, 12)
    assert seq.intrinsics.cx == pytest.approx(7.5)
    frame = seq.frame(0)
    assert frame.rgb.shape == (12, 16, 3) and frame.depth_m.shape == (12, 16)
    (box,) = frame.boxes
    assert box.box_xyxy_px == pytest.approx((4.0, 2.0, 12.0, 10.0))
    assert seq.has_annotations and seq.boxes(1) == ()


def test_annotations_keyed_by_rgb_file_name(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text("red_bull 5\n")
    annotations = {"0.100000.png": avd_entry([(1, 2, 10, 12, 5, 2), (3, 3, 3, 3, 5, 1)])}
    seq = read_tum(write_tum(tmp_path, annotations=annotations))
    big, tiny = seq.boxes(1)
    assert (big.instance_id, big.category, big.difficulty) == (5, "can", 2)
    assert big.box_xyxy_px == (1.0, 2.0, 11.0, 13.0) and not big.ignored
    assert tiny.ignored  # 1x1 px is under the size filter (1.7 px at 32x24)
    assert seq.instances[5].name == "red_bull"


# --- bad inputs -----------------------------------------------------------------------------


def test_missing_folder(tmp_path):
    with raises_input_error(tmp_path / "nope", match="does not exist"):
        read_tum(tmp_path / "nope")


def test_missing_depth_txt(tmp_path):
    folder = write_tum(tmp_path)
    (folder / "depth.txt").unlink()
    with raises_input_error(folder / "depth.txt", match="does not exist"):
        read_tum(folder)


def test_empty_rgb_txt(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "rgb.txt", ["# color images", "", "# nothing"])
    with raises_input_error(folder / "rgb.txt", match="no entries"):
        read_tum(folder)


def test_malformed_rgb_txt_line(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "rgb.txt", ["# header", "0.000000 rgb/0.000000.png", "0.1"])
    with raises_input_error(folder / "rgb.txt", line=3, match="timestamp path"):
        read_tum(folder)


def test_rgb_txt_timestamp_not_a_number(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "rgb.txt", ["zero rgb/0.000000.png"])
    with raises_input_error(folder / "rgb.txt", line=1, match="not a number"):
        read_tum(folder)


def test_malformed_depth_txt(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "depth.txt", ["# depth", "0.0 depth/0.000000.png", "nan depth/x.png"])
    with raises_input_error(folder / "depth.txt", line=3):
        read_tum(folder)


def test_listed_file_that_does_not_exist(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "depth.txt", ["0.0 depth/0.000000.png", "0.1 depth/missing.png"])
    with raises_input_error(folder / "depth.txt", line=2, match="depth/missing.png"):
        read_tum(folder)


def test_no_pair_within_tolerance(tmp_path):
    folder = write_tum(tmp_path, rgb_times=(0.0, 1.0), depth_times=(0.5, 1.5))
    with raises_input_error(folder / "rgb.txt", match="no rgb/depth pair within"):
        read_tum(folder)


def test_malformed_groundtruth(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "groundtruth.txt", ["# gt", "0.0 0 0 0 0 0 0 1", "0.1 0 0 0 0 0 1"])
    with raises_input_error(folder / "groundtruth.txt", line=3, match="8 fields"):
        read_tum(folder)


def test_nan_pose_in_groundtruth(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "groundtruth.txt", ["0.0 0 0 0 0 0 0 1", "0.1 0 nan 0 0 0 0 1"])
    with raises_input_error(folder / "groundtruth.txt", line=2, match="NaN"):
        read_tum(folder)


def test_non_rotation_quaternion(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "groundtruth.txt", ["0.0 0 0 0 0 0 0 1", "0.1 0 0 0 0 0 0.1 1.2"])
    with raises_input_error(folder / "groundtruth.txt", line=2, match="not a rotation"):
        read_tum(folder)


def test_duplicate_groundtruth_timestamp(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "groundtruth.txt", ["0.0 0 0 0 0 0 0 1", "0.0 1 0 0 0 0 0 1"])
    with raises_input_error(folder / "groundtruth.txt", line=2, match="duplicate"):
        read_tum(folder)


def test_empty_groundtruth(tmp_path):
    folder = write_tum(tmp_path)
    write_lines(folder / "groundtruth.txt", ["# nothing yet"])
    with raises_input_error(folder / "groundtruth.txt", match="no poses"):
        read_tum(folder)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("fx: [1, 2", "invalid YAML"),
        ("- 1\n- 2\n", "expected a mapping"),
        ("fx: 1\nfy: 1\ncx: 1\n", "missing cy"),
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\nfocal: 3\n", "unknown keys"),
        ("fx: -1\nfy: 1\ncx: 1\ncy: 1\n", "not positive"),
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\nmodel: FANCY\n", "model"),
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\nmodel: OPENCV\ndistortion: [1, 2]\n", "takes 4"),
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\nwidth: 3.5\n", "positive integer"),
    ],
)
def test_bad_intrinsics_file(tmp_path, text, match):
    folder = write_tum(tmp_path)
    (folder / "intrinsics.yaml").write_text(text)
    with raises_input_error(folder / "intrinsics.yaml", match=match):
        read_tum(folder)


def test_missing_intrinsics_path(tmp_path):
    folder = write_tum(tmp_path / "seq")
    with raises_input_error(tmp_path / "cam.yaml", match="does not exist"):
        read_tum(folder, intrinsics_path=tmp_path / "cam.yaml")


def test_bad_intrinsics_flag(tmp_path):
    folder = write_tum(tmp_path)
    with raises_input_error(folder, match="fx"):
        read_tum(folder, intrinsics_override={"fx": 0})
    with pytest.raises(ValueError, match="intrinsics_override"):
        read_tum(folder, intrinsics_override={"k1": 0.1})


def test_unreadable_image(tmp_path):
    folder = write_tum(tmp_path)
    seq = read_tum(folder)
    path = folder / "rgb" / "0.100000.png"
    path.write_bytes(b"garbage")
    with raises_input_error(path, match="not a readable image"):
        seq.frame(1)


def test_truncated_image(tmp_path):
    folder = write_tum(tmp_path)
    seq = read_tum(folder)
    path = folder / "depth" / "0.200000.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with raises_input_error(path, match="truncated PNG"):
        seq.frame(2)


def test_rgb_and_depth_of_different_sizes(tmp_path):
    folder = write_tum(tmp_path, depth_size=(16, 12))
    seq = read_tum(folder)
    with raises_input_error(seq.records[0].depth_path, match="depth is 16x12 but its rgb"):
        seq.frame(0)


def test_image_of_other_size_than_camera(tmp_path):
    folder = write_tum(
        tmp_path, intrinsics={"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 64, "height": 48}
    )
    with raises_input_error(read_tum(folder).records[0].rgb_path, match="camera is 64x48"):
        read_tum(folder).frame(0)


def test_depth_that_is_not_16_bit(tmp_path):
    folder = write_tum(tmp_path)
    write_png(folder / "depth" / "0.000000.png", rgb_image())
    with raises_input_error(folder / "depth" / "0.000000.png", match="not 16-bit"):
        read_tum(folder).frame(0)


def test_annotations_naming_an_unknown_image(tmp_path):
    folder = write_tum(tmp_path, annotations={"9.999999.png": avd_entry()})
    with raises_input_error(folder / "annotations.json", match="9.999999.png"):
        read_tum(folder)


def test_errors_are_input_errors_not_crashes(tmp_path):
    folder = write_tum(tmp_path)
    write_png(folder / "depth" / "0.000000.png", depth_image((32, 24)))
    (folder / "rgb.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError):
        read_tum(folder)


def test_a_repeated_rgb_timestamp_is_dropped_with_a_warning(tmp_path):
    from mapping.errors import InputWarning

    folder = write_tum(
        tmp_path / "seq", rgb_times=(0.0, 0.1, 0.1, 0.2), depth_times=(0.0, 0.1, 0.11, 0.2)
    )
    with pytest.warns(InputWarning, match=r"rgb.txt:\d+: timestamp 0.1 repeats"):
        seq = read_tum(folder)
    assert list(seq.timestamps) == [0.0, 0.1, 0.2]


def test_intrinsics_that_disagree_with_the_images_are_refused(tmp_path):
    folder = write_tum(tmp_path / "seq", intrinsics={"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5,
                                                      "width": 64, "height": 48})  # fmt: skip
    with pytest.raises(InputError, match="image is 32x24 but the camera is 64x48"):
        read_tum(folder).frame(0)
