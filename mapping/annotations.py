"""AVD-style annotations, shared by the readers: instance names, boxes and move pointers."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mapping import imageio
from mapping.errors import InputError
from mapping.frame import BoxAnnotation, Instance, Neighbor

INSTANCE_MAP = "instance_id_map.txt"
INSTANCE_CATEGORIES = "instance_categories.txt"
VISIBILITY = "box_visibility.json"
INSTANCE_BOXES = "instance_boxes.json"
CATEGORIES = ("can", "bottle", "box", "soap", "other")
MOVES = ("forward", "backward", "left", "right", "rotate_cw", "rotate_ccw")

# Name words that give away a category, checked in this order (so "glass_bottle" beats "coca").
# Built from AVD's instance names; anything unmatched is "other".
_CATEGORY_KEYWORDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("bottle", ("bottle",)),
    ("can", ("can",)),
    ("box", ("box",)),
    ("soap", ("soap", "softsoap", "handsoap", "dish_soap")),
    ("can", ("pringles", "red_bull", "soda", "tuna", "albacore", "bumblebee", "chowder", "soup")),
    ("can", ("hunts", "beer")),
    ("box", ("cereal", "oats", "granola", "nutrigrain", "chewy", "rice", "crackers", "tissues")),
    ("box", ("kleenex", "fruit_snaks", "fruit_snacks", "cheerios")),
    ("bottle", ("shampoo", "listerine", "syrup", "hot_sauce", "ketchup", "mustard", "lotion")),
    ("bottle", ("detergent", "juice", "water", "pepto_bismol", "mouthwash")),
)

Annotations = dict[str, dict[str, Any]]


def find_instance_map(folder: str | Path) -> Path | None:
    """``instance_id_map.txt`` in ``folder`` or its parent (AVD keeps it at the dataset root)."""
    folder = Path(folder)
    for candidate in (folder / INSTANCE_MAP, folder.parent / INSTANCE_MAP):
        if candidate.is_file():
            return candidate
    return None


def read_instance_map(folder: str | Path) -> dict[int, Instance]:
    """The instances named by ``instance_id_map.txt`` (``name id`` lines), by id; {} if absent.

    Categories come from ``instance_categories.txt`` (``name category`` lines) beside the map,
    else from keywords in the name.
    """
    path = find_instance_map(folder)
    if path is None:
        return {}
    categories = _read_categories(path.parent / INSTANCE_CATEGORIES)
    instances: dict[int, Instance] = {}
    for n, fields in _text_lines(path):
        if len(fields) != 2:
            raise InputError(path, f"expected 'name id', got {len(fields)} fields", line=n)
        name, raw_id = fields
        try:
            instance_id = int(raw_id)
        except ValueError:
            raise InputError(path, f"instance id {raw_id!r} is not an integer", line=n) from None
        if instance_id in instances:
            raise InputError(path, f"instance id {instance_id} appears twice", line=n)
        category = categories.get(name) or category_from_name(name)
        instances[instance_id] = Instance(instance_id, name, category)
    return instances


def read_instance_boxes(folder: str | Path) -> dict[int, dict[str, Any]] | None:
    """The instances' 3D boxes of a scene folder's ``instance_boxes.json``, None without one.

    The file (ours, written with synthetic worlds) maps each instance id to
    ``{"centre_m": [x, y, z], "size_m": [sx, sy, sz], "yaw_rad": a}`` in the world frame of
    the scene's ground-truth poses: the box's centre, its sides along its own axes, and its
    turn about the world's z axis.
    """
    path = Path(folder) / INSTANCE_BOXES
    if not path.is_file():
        return None
    document = load_json(path)
    instances = document.get("instances") if isinstance(document, dict) else None
    if not isinstance(instances, dict):
        raise InputError(path, "expected {'instances': {id: {centre_m, size_m, yaw_rad}}}")
    out = {}
    for key, box in instances.items():
        try:
            centre = [float(v) for v in box["centre_m"]]
            size = [float(v) for v in box["size_m"]]
            out[int(key)] = {"centre_m": centre, "size_m": size, "yaw_rad": float(box["yaw_rad"])}
        except (KeyError, TypeError, ValueError):
            raise InputError(
                path, f"instance {key!r}: needs centre_m, size_m and yaw_rad"
            ) from None
        if len(centre) != 3 or len(size) != 3 or not all(map(math.isfinite, centre + size)):
            raise InputError(path, f"instance {key!r}: centre_m and size_m need 3 finite numbers")
    return out


def category_from_name(name: str) -> str:
    """A category guessed from an instance name's words, ``other`` when none fits."""
    words = "_" + "_".join(w for w in re.split(r"[^a-z0-9]+", name.lower()) if w) + "_"
    for category, keywords in _CATEGORY_KEYWORDS:
        if any(f"_{k}_" in words for k in keywords):
            return category
    return "other"


def read_avd_annotations(
    path: str | Path, instances: Mapping[int, Instance] | None = None
) -> Annotations:
    """AVD's ``annotations.json``, validated: ``{image_name: {"boxes": ..., "moves": ...}}``.

    ``boxes`` is a tuple of ``BoxAnnotation`` in pixel-edge coordinates of the raw image;
    ``moves`` maps each of AVD's move names that has a pointer to the image it points to.
    ``instances`` defaults to the instance map beside the file (or in its parent); when it is
    non-empty, every box's instance id must be in it. ``box_visibility.json`` beside the file
    (``{image_name: [visibility per box]}``) fills ``BoxAnnotation.visibility``.
    """
    path = Path(path)
    if instances is None:
        instances = read_instance_map(path.parent)
    data = load_json(path)
    if not isinstance(data, dict):
        raise InputError(path, f"expected an object of images, got {type(data).__name__}")
    visibility = _read_visibility(path.parent / VISIBILITY, data)
    out: Annotations = {}
    for image, entry in data.items():
        if not isinstance(entry, dict):
            raise InputError(path, f"{image}: expected an object, got {type(entry).__name__}")
        boxes = _parse_boxes(path, image, entry.get("bounding_boxes", []), instances)
        vis = visibility.get(image)
        if vis is not None:
            if len(vis) != len(boxes):
                raise InputError(
                    path.parent / VISIBILITY,
                    f"{image}: {len(vis)} visibilities for {len(boxes)} boxes in {path.name}",
                )
            boxes = [_with_visibility(b, v) for b, v in zip(boxes, vis)]
        out[image] = {"boxes": tuple(boxes), "moves": _parse_moves(path, image, entry)}
    return out


def adjacency_from_moves(
    annotations: Annotations, index_of: Mapping[str, int], source: str | Path
) -> dict[int, tuple[Neighbor, ...]]:
    """The view graph of AVD's move pointers: ``Neighbor(index, move)`` per pointer.

    ``index_of`` maps image names (as the annotations spell them) to frame indices; every frame
    gets an entry, those without pointers an empty one. ``source`` (the annotations file) is
    named when a pointer leads to an image that is not in ``index_of``.
    """
    graph: dict[int, tuple[Neighbor, ...]] = {i: () for i in index_of.values()}
    for image, entry in annotations.items():
        if image not in index_of:
            raise InputError(source, f"{image} is annotated but is not an image of the sequence")
        links = []
        for move, target in entry["moves"].items():
            if target not in index_of:
                raise InputError(
                    source, f"{image}: {move} points to {target}, which is not an image"
                )
            links.append(Neighbor(index_of[target], move))
        graph[index_of[image]] = tuple(links)
    return graph


def _text_lines(path: Path):
    """``(line number, fields)`` of a whitespace-separated text file, skipping blanks and #."""
    for n, line in imageio.data_lines(path):
        yield n, line.split()


def _read_categories(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    categories = {}
    for n, fields in _text_lines(path):
        if len(fields) != 2:
            raise InputError(path, f"expected 'name category', got {len(fields)} fields", line=n)
        name, category = fields
        if category not in CATEGORIES:
            raise InputError(
                path, f"category {category!r} is not one of {', '.join(CATEGORIES)}", line=n
            )
        categories[name] = category
    return categories


def load_json(path: Path) -> Any:
    """The JSON document in ``path``, or an ``InputError`` naming the file (and the line)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON: {e.msg} (column {e.colno})", line=e.lineno) from None


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _parse_boxes(
    path: Path, image: str, raw: Any, instances: Mapping[int, Instance]
) -> list[BoxAnnotation]:
    if not isinstance(raw, list):
        raise InputError(path, f"{image}: bounding_boxes is not a list")
    return [_parse_box(path, image, k, box, instances) for k, box in enumerate(raw)]


def _parse_box(
    path: Path, image: str, k: int, box: Any, instances: Mapping[int, Instance]
) -> BoxAnnotation:
    where = f"{image}: box {k}"
    if not isinstance(box, list) or len(box) != 6 or not all(_is_number(v) for v in box):
        raise InputError(
            path, f"{where} is {box!r}, not 6 numbers [xmin, ymin, xmax, ymax, id, difficulty]"
        )
    xmin, ymin, xmax, ymax, raw_id, difficulty = box
    if min(xmin, ymin) < 0:
        raise InputError(path, f"{where} has negative coordinates {box[:4]}")
    if xmax < xmin or ymax < ymin:
        raise InputError(path, f"{where} has xmax < xmin or ymax < ymin: {box[:4]}")
    if raw_id != int(raw_id) or difficulty != int(difficulty):
        raise InputError(path, f"{where}: instance id and difficulty must be integers")
    instance_id = int(raw_id)
    instance = instances.get(instance_id)
    if instance is None and instances:
        raise InputError(path, f"{where}: instance id {instance_id} is not in the instance map")
    # AVD's xmax/ymax are inclusive pixel indices; pixel-edge boxes end one past them.
    return BoxAnnotation(
        box_xyxy_px=(float(xmin), float(ymin), float(xmax) + 1.0, float(ymax) + 1.0),
        instance_id=instance_id,
        category=instance.category if instance else "other",
        difficulty=int(difficulty),
    )


def _parse_moves(path: Path, image: str, entry: Mapping[str, Any]) -> dict[str, str]:
    moves = {}
    for move in MOVES:
        target = entry.get(move)
        if target in (None, ""):
            continue
        if not isinstance(target, str):
            raise InputError(path, f"{image}: {move} is {target!r}, not an image name")
        moves[move] = target
    return moves


def _read_visibility(path: Path, annotations: Mapping[str, Any]) -> dict[str, list[float | None]]:
    if not path.is_file():
        return {}
    data = load_json(path)
    if not isinstance(data, dict):
        raise InputError(path, f"expected an object of images, got {type(data).__name__}")
    for image, values in data.items():
        if image not in annotations:
            raise InputError(path, f"{image} is not in annotations.json")
        ok = isinstance(values, list) and all(
            v is None or (_is_number(v) and 0.0 <= v <= 1.0) for v in values
        )
        if not ok:
            raise InputError(path, f"{image}: expected a list of visibilities in [0, 1] or null")
    return data


def _with_visibility(box: BoxAnnotation, visibility: float | None) -> BoxAnnotation:
    return dataclasses.replace(box, visibility=None if visibility is None else float(visibility))
