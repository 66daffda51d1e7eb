from __future__ import annotations

import json

import pytest

from mapping.annotations import (
    adjacency_from_moves,
    category_from_name,
    read_avd_annotations,
    read_instance_map,
)
from mapping.frame import Instance, Neighbor
from tests.mapping.builders import avd_entry, raises_input_error

INSTANCE_MAP = "coca_cola_glass_bottle 1\npringles_bbq 2\n# a comment\n\nexpo_marker_red 3\n"


def write_annotations(folder, data) -> object:
    path = folder / "annotations.json"
    path.write_text(json.dumps(data))
    return path


def test_instance_map_in_folder(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text(INSTANCE_MAP)
    instances = read_instance_map(tmp_path)
    assert instances == {
        1: Instance(1, "coca_cola_glass_bottle", "bottle"),
        2: Instance(2, "pringles_bbq", "can"),
        3: Instance(3, "expo_marker_red", "other"),
    }


def test_instance_map_in_parent_folder(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text(INSTANCE_MAP)
    scene = tmp_path / "Home_001_1"
    scene.mkdir()
    assert set(read_instance_map(scene)) == {1, 2, 3}


def test_instance_categories_file_wins(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text(INSTANCE_MAP)
    (tmp_path / "instance_categories.txt").write_text("expo_marker_red box\n")
    instances = read_instance_map(tmp_path)
    assert instances[3].category == "box"
    assert instances[2].category == "can"  # not in the file: keywords still apply


def test_missing_instance_map_is_empty(tmp_path):
    assert read_instance_map(tmp_path) == {}


@pytest.mark.parametrize(
    ("name", "category"),
    [
        ("coca_cola_glass_bottle", "bottle"),
        ("red_bull", "can"),
        ("pringles_bbq", "can"),
        ("bumblebee_albacore", "can"),
        ("honey_bunches_of_oats_with_almonds", "box"),
        ("mahatma_rice", "box"),
        ("softsoap_white", "soap"),
        ("vo5_tea_therapy_healthful_green_tea_smoothing_shampoo", "bottle"),
        ("tapatio_hot_sauce", "bottle"),
        ("expo_marker_red", "other"),
        ("candle", "other"),  # "can" only as a whole word
        ("Tissue-Box", "box"),
    ],
)
def test_category_from_name(name, category):
    assert category_from_name(name) == category


def test_malformed_instance_map_line(tmp_path):
    path = tmp_path / "instance_id_map.txt"
    path.write_text("a_bottle 1\nno_id_here\n")
    with raises_input_error(path, line=2):
        read_instance_map(tmp_path)


def test_instance_map_id_not_integer(tmp_path):
    path = tmp_path / "instance_id_map.txt"
    path.write_text("# header\na_bottle one\n")
    with raises_input_error(path, line=2, match="not an integer"):
        read_instance_map(tmp_path)


def test_instance_map_duplicate_id(tmp_path):
    path = tmp_path / "instance_id_map.txt"
    path.write_text("a 1\nb 1\n")
    with raises_input_error(path, line=2, match="twice"):
        read_instance_map(tmp_path)


def test_bad_category(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text("a 1\n")
    path = tmp_path / "instance_categories.txt"
    path.write_text("a vegetable\n")
    with raises_input_error(path, line=1, match="vegetable"):
        read_instance_map(tmp_path)


def test_boxes_become_pixel_edge_boxes(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text(INSTANCE_MAP)
    path = write_annotations(
        tmp_path, {"a.jpg": avd_entry([(10, 20, 29, 39, 2, 3)], forward="b.jpg"), "b.jpg": {}}
    )
    annotations = read_avd_annotations(path)
    (box,) = annotations["a.jpg"]["boxes"]
    assert box.box_xyxy_px == (10.0, 20.0, 30.0, 40.0)
    assert (box.width_px, box.height_px) == (20.0, 20.0)
    assert (box.instance_id, box.category, box.difficulty, box.visibility) == (2, "can", 3, None)
    assert annotations["a.jpg"]["moves"] == {"forward": "b.jpg"}
    assert annotations["b.jpg"] == {"boxes": (), "moves": {}}


def test_one_pixel_box(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(5, 5, 5, 5, 1, 1)])})
    (box,) = read_avd_annotations(path)["a.jpg"]["boxes"]
    assert box.box_xyxy_px == (5.0, 5.0, 6.0, 6.0)
    assert box.category == "other"  # no instance map


def test_visibility_file(tmp_path):
    path = write_annotations(
        tmp_path, {"a.jpg": avd_entry([(0, 0, 9, 9, 1, 1), (10, 10, 19, 19, 1, 2)])}
    )
    (tmp_path / "box_visibility.json").write_text(json.dumps({"a.jpg": [0.25, None]}))
    boxes = read_avd_annotations(path)["a.jpg"]["boxes"]
    assert [b.visibility for b in boxes] == [0.25, None]


def test_visibility_count_mismatch(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(0, 0, 9, 9, 1, 1)])})
    vis = tmp_path / "box_visibility.json"
    vis.write_text(json.dumps({"a.jpg": [0.5, 0.5]}))
    with raises_input_error(vis, match="a.jpg"):
        read_avd_annotations(path)


def test_invalid_json_names_line(tmp_path):
    path = tmp_path / "annotations.json"
    path.write_text('{\n  "a.jpg": {\n    "bounding_boxes": [,]\n  }\n}\n')
    with raises_input_error(path, line=3, match="invalid JSON"):
        read_avd_annotations(path)


@pytest.mark.parametrize(
    "box",
    [
        [1, 2, 3, 4, 5],
        [1, 2, 3, 4, 5, 6, 7],
        [1, 2, 3, "x", 1, 1],
        "0 0 10 10 1 1",
        [1, 2, 3, 4, True, 1],
    ],
)
def test_malformed_box(tmp_path, box):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(0, 0, 9, 9, 1, 1), box])})
    with raises_input_error(path, match=r"a\.jpg: box 1 .*not 6 numbers"):
        read_avd_annotations(path)


def test_box_with_xmax_below_xmin(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(10, 0, 9, 9, 1, 1)])})
    with raises_input_error(path, match=r"a\.jpg: box 0 .*xmax < xmin"):
        read_avd_annotations(path)


def test_box_with_negative_coordinates(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(-1, 0, 9, 9, 1, 1)])})
    with raises_input_error(path, match=r"a\.jpg: box 0 .*negative"):
        read_avd_annotations(path)


def test_instance_id_not_in_map(tmp_path):
    (tmp_path / "instance_id_map.txt").write_text(INSTANCE_MAP)
    path = write_annotations(tmp_path, {"a.jpg": avd_entry([(0, 0, 9, 9, 77, 1)])})
    with raises_input_error(path, match="instance id 77"):
        read_avd_annotations(path)


def test_annotations_not_an_object(tmp_path):
    path = write_annotations(tmp_path, [1, 2])
    with raises_input_error(path, match="expected an object"):
        read_avd_annotations(path)


def test_move_pointers_become_adjacency(tmp_path):
    path = write_annotations(
        tmp_path,
        {
            "a.jpg": avd_entry(rotate_cw="b.jpg", forward="c.jpg"),
            "b.jpg": avd_entry(rotate_ccw="a.jpg"),
        },
    )
    index_of = {"a.jpg": 0, "b.jpg": 1, "c.jpg": 2}
    graph = adjacency_from_moves(read_avd_annotations(path), index_of, path)
    assert set(graph[0]) == {Neighbor(1, "rotate_cw"), Neighbor(2, "forward")}
    assert graph[1] == (Neighbor(0, "rotate_ccw"),)
    assert graph[2] == ()


def test_pointer_to_missing_image(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry(left="ghost.jpg")})
    annotations = read_avd_annotations(path)
    with raises_input_error(path, match=r"a\.jpg: left points to ghost\.jpg"):
        adjacency_from_moves(annotations, {"a.jpg": 0}, path)


def test_pointer_that_is_not_a_name(tmp_path):
    path = write_annotations(tmp_path, {"a.jpg": avd_entry(left=3)})
    with raises_input_error(path, match=r"a\.jpg: left"):
        read_avd_annotations(path)
