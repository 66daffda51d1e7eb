"""The TUM RGB-D reader: ``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt`` and intrinsics.

TUM's format carries no intrinsics, so they come from a file in the folder (or one the user
names) and flags, with the Freiburg defaults (fx = fy = 525, cx = 319.5, cy = 239.5) otherwise.
"""

from __future__ import annotations

import json
import math
import numbers
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mapping import imageio
from mapping.annotations import read_avd_annotations, read_instance_map
from mapping.camera import MODELS, CameraModel
from mapping.errors import InputError, InputWarning
from mapping.frame import Intrinsics
from mapping.geometry import T_from_xyz_quat_xyzw, interpolate_poses
from mapping.sequence import FrameRecord, Sequence, video_adjacency

DEFAULT_INTRINSICS = {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
DEFAULT_DEPTH_FACTOR = 5000.0
INTRINSICS_FILES = ("intrinsics.yaml", "intrinsics.yml", "intrinsics.json", "camera.yaml")
OVERRIDE_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
QUATERNION_TOLERANCE = 1e-3

_FILE_KEYS = (*OVERRIDE_KEYS, "model", "distortion", "depth_factor")
# How many OpenCV coefficients an intrinsics file may list for each model.
_DISTORTION_COUNTS = {
    "SIMPLE_PINHOLE": (0,),
    "PINHOLE": (0,),
    "SIMPLE_RADIAL": (4,),
    "RADIAL": (4,),
    "OPENCV": (4,),
    "FULL_OPENCV": (5, 8),
    "OPENCV_FISHEYE": (4,),
}


def read_tum(
    folder: str | Path,
    *,
    association_tolerance_s: float = 0.02,
    depth_factor: float | None = None,
    intrinsics_path: str | Path | None = None,
    intrinsics_override: Mapping[str, float | int | None] | None = None,
    resize_width: int | None = None,
    undistort: bool = True,
) -> Sequence:
    """A TUM RGB-D folder as a ``Sequence``; every file is checked now, images are read lazily.

    ``depth_factor`` (depth units per metre) and ``intrinsics_override`` (any of fx, fy, cx, cy,
    width, height; None values are ignored) win over the intrinsics file.
    """
    folder = _checked_folder(folder)
    rgb = read_file_list(folder / "rgb.txt")
    depth = read_file_list(folder / "depth.txt")
    pairs = associate(
        np.array([t for t, _, _ in rgb]),
        np.array([t for t, _, _ in depth]),
        association_tolerance_s,
    )
    if not pairs:
        raise InputError(folder / "rgb.txt", _no_pair_problem(rgb, depth, association_tolerance_s))
    pairs = _without_repeated_times(pairs, rgb, folder / "rgb.txt")
    settings = _intrinsics_settings(folder, intrinsics_path)
    camera = _camera(folder, settings, intrinsics_override, rgb[pairs[0][0]][1])
    factor = _depth_factor(folder, depth_factor, settings)
    _check_depth_unit(depth[pairs[len(pairs) // 2][1]][1], factor)
    times = np.array([rgb[i][0] for i, _ in pairs])
    poses = _poses(folder / "groundtruth.txt", times)
    instances = read_instance_map(folder)
    annotations_path = folder / "annotations.json"
    boxes = _boxes_by_image(annotations_path, instances, [p for _, p, _ in rgb])
    records = [
        FrameRecord(
            name=rgb[i][1].stem,
            timestamp=rgb[i][0],
            rgb_path=rgb[i][1],
            depth_path=depth[j][1],
            depth_scale_m=1.0 / factor,
            T_world_cam=pose,
            boxes=boxes.get(rgb[i][1].name, ()),
        )
        for (i, j), pose in zip(pairs, poses)
    ]
    return Sequence(
        path=folder,
        format="tum",
        records=records,
        camera=camera,
        adjacency=video_adjacency(len(records)),
        instances=instances,
        has_annotations=annotations_path.is_file(),
        resize_width=resize_width,
        undistort=undistort,
    )


def _without_repeated_times(pairs, rgb, path: Path) -> list[tuple[int, int]]:
    """The pairs with a frame whose timestamp repeats the one before it dropped, with a warning."""
    kept = []
    for i, j in pairs:
        if kept and rgb[i][0] == rgb[kept[-1][0]][0]:
            warnings.warn(
                f"{path}:{rgb[i][2]}: timestamp {rgb[i][0]} repeats line {rgb[kept[-1][0]][2]}; "
                "frame dropped",
                InputWarning,
                stacklevel=2,
            )
            continue
        kept.append((i, j))
    return kept


def read_file_list(path: str | Path) -> list[tuple[float, Path, int]]:
    """``(timestamp, file, line number)`` per entry of a TUM ``timestamp path`` list.

    Paths are relative to the list's folder; each file must exist.
    """
    path = Path(path)
    entries = []
    for n, line in _data_lines(path):
        fields = line.split(maxsplit=1)
        if len(fields) != 2:
            raise InputError(path, f"expected 'timestamp path', got {line!r}", line=n)
        timestamp = _number(path, n, fields[0], "timestamp")
        if entries and timestamp < entries[-1][0]:
            before = f"line {entries[-1][2]}'s {entries[-1][0]:.6f}"
            problem = f"timestamp {fields[0]} is earlier than {before}: lists are in time order"
            raise InputError(path, problem, line=n)
        file = path.parent / fields[1].strip()
        if not file.is_file():
            raise InputError(path, f"{fields[1].strip()} does not exist", line=n)
        entries.append((timestamp, file, n))
    if not entries:
        raise InputError(path, "no entries (expected 'timestamp path' lines)")
    return entries


def associate(
    first_s: np.ndarray, second_s: np.ndarray, tolerance_s: float
) -> list[tuple[int, int]]:
    """One-to-one pairs ``(i, j)`` with ``|first_s[i] - second_s[j]| <= tolerance_s``.

    Greedy by smallest time difference, as TUM's ``associate.py``; pairs come in order of
    ``first_s``.
    """
    first_s, second_s = np.asarray(first_s, float), np.asarray(second_s, float)
    order = np.argsort(second_s, kind="stable")
    sorted_second = second_s[order]
    # A hair of slack in the window search; the exact test below decides.
    lo = np.searchsorted(sorted_second, first_s - tolerance_s - 1e-9, side="left")
    hi = np.searchsorted(sorted_second, first_s + tolerance_s + 1e-9, side="right")
    candidates = []
    for i in range(len(first_s)):
        for j in order[lo[i] : hi[i]]:
            diff = abs(first_s[i] - second_s[j])
            if diff <= tolerance_s:
                candidates.append((diff, i, int(j)))
    candidates.sort()
    used_first: set[int] = set()
    used_second: set[int] = set()
    pairs = []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    pairs.sort(key=lambda p: (first_s[p[0]], p[0]))
    return pairs


def read_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and camera-to-world poses (Nx4x4) of a TUM trajectory, sorted by time."""
    path = Path(path)
    times, poses, first_line = [], [], {}
    for n, line in _data_lines(path):
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise InputError(
                path,
                f"expected 8 fields 'timestamp tx ty tz qx qy qz qw', got {len(fields)}",
                line=n,
            )
        values = [_number(path, n, f, "value") for f in fields]
        quat = np.array(values[4:])
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise InputError(
                path, f"quaternion {values[4:]} has norm {norm:.6g}: not a rotation", line=n
            )
        if values[0] in first_line:
            raise InputError(
                path,
                f"duplicate timestamp {fields[0]} (first on line {first_line[values[0]]})",
                line=n,
            )
        first_line[values[0]] = n
        times.append(values[0])
        poses.append(T_from_xyz_quat_xyzw(np.array(values[1:4]), quat / norm))
    if not times:
        raise InputError(path, "no poses (expected 'timestamp tx ty tz qx qy qz qw' lines)")
    order = np.argsort(times, kind="stable")
    return np.array(times)[order], np.array(poses)[order]


def read_intrinsics_file(path: str | Path) -> dict[str, Any]:
    """An intrinsics file (YAML or JSON), validated; only the keys it gives are returned."""
    path = Path(path)
    data = _load_mapping(path)
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise InputError(path, f"unknown keys {unknown} (known: {', '.join(_FILE_KEYS)})")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(path, f"missing {', '.join(missing)}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        out[key] = _setting(key, value, lambda problem: InputError(path, problem))
    if "model" in out or "distortion" in out:
        out["model"], out["distortion"] = _model_and_distortion(path, out)
    if "width" in out and "height" in out:
        problem = _principal_point_problem(out)
        if problem:
            raise InputError(path, problem)
    return out


def _principal_point_problem(values: Mapping[str, Any]) -> str | None:
    """Why the principal point cannot belong to a ``width`` x ``height`` image, or None."""
    cx, cy, w, h = (values[k] for k in ("cx", "cy", "width", "height"))
    if 0 <= cx <= w and 0 <= cy <= h:
        return None
    return f"principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image: wrong intrinsics?"


def _checked_folder(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder does not exist")
    if not folder.is_dir():
        raise InputError(folder, "is a file, not a TUM folder")
    return folder


def _data_lines(path: Path):
    """``(line number, stripped line)`` of a text file, skipping blank lines and # comments."""
    if not path.is_file():
        raise InputError(path, "does not exist")
    yield from imageio.data_lines(path)


def _number(path: Path, line: int, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"{what} {text!r} is not a number", line=line) from None
    if not math.isfinite(value):
        raise InputError(path, f"{what} {text!r} is NaN or infinite", line=line)
    return value


def _no_pair_problem(rgb: list, depth: list, tolerance_s: float) -> str:
    return (
        f"no rgb/depth pair within the association tolerance of {tolerance_s} s "
        f"(rgb times {rgb[0][0]:.6f}..{rgb[-1][0]:.6f}, "
        f"depth times {depth[0][0]:.6f}..{depth[-1][0]:.6f} in depth.txt)"
    )


def _poses(path: Path, times: np.ndarray) -> list[np.ndarray | None]:
    if not path.exists():
        return [None] * len(times)
    gt_times, gt_poses = read_groundtruth(path)
    return interpolate_poses(gt_times, gt_poses, times)


def _intrinsics_settings(folder: Path, intrinsics_path: str | Path | None) -> dict[str, Any]:
    if intrinsics_path is not None:
        path = Path(intrinsics_path)
        if not path.is_file():
            raise InputError(path, "intrinsics file does not exist")
        return read_intrinsics_file(path)
    for name in INTRINSICS_FILES:
        if (folder / name).is_file():
            return read_intrinsics_file(folder / name)
    return {}


def _load_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(e, "problem", None) or next(iter(str(e).splitlines()), "")
        raise InputError(path, f"invalid YAML: {problem}", line=line) from None
    if not isinstance(data, dict):
        raise InputError(path, "expected a mapping with fx, fy, cx, cy (and optional others)")
    return data


def _setting(key: str, value: Any, error) -> Any:
    """A validated intrinsics setting; ``error(problem)`` builds the exception to raise."""
    if key == "model":
        if value not in MODELS:
            raise error(f"model {value!r} is not one of {', '.join(MODELS)}")
        return value
    if key == "distortion":
        if not isinstance(value, list) or not all(_finite(v) for v in value):
            raise error(f"distortion {value!r} is not a list of numbers")
        return tuple(float(v) for v in value)
    if not _finite(value):
        raise error(f"{key} {value!r} is not a finite number")
    if key in ("width", "height"):
        if value != int(value) or value <= 0:
            raise error(f"{key} {value!r} is not a positive integer")
        return int(value)
    if key in ("fx", "fy", "depth_factor") and value <= 0:
        raise error(f"{key} {value!r} is not positive")
    return float(value)


def _finite(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _camera(
    folder: Path,
    settings: Mapping[str, Any],
    override: Mapping[str, float | int | None] | None,
    first_rgb: Path,
) -> CameraModel:
    values = {**DEFAULT_INTRINSICS, **settings}
    for key, value in (override or {}).items():
        if key not in OVERRIDE_KEYS:
            raise ValueError(f"intrinsics_override takes {', '.join(OVERRIDE_KEYS)}, not {key!r}")
        if value is not None:
            values[key] = _setting(
                key, value, lambda p: InputError(folder, f"intrinsics flag: {p}")
            )
    if "width" not in values or "height" not in values:
        h, w = imageio.read_rgb(first_rgb).shape[:2]
        values.setdefault("width", w)
        values.setdefault("height", h)
    given = {k for k, v in {**settings, **(override or {})}.items() if v is not None}
    problem = _principal_point_problem(values) if given & {"cx", "cy"} else None
    if problem:  # the defaults are TUM's Freiburg camera: only what the user gave is judged
        raise InputError(folder, f"intrinsics (file or flags): {problem}")
    intrinsics = Intrinsics(
        values["width"], values["height"], values["fx"], values["fy"], values["cx"], values["cy"]
    )
    return CameraModel(intrinsics, values.get("model", "PINHOLE"), values.get("distortion", ()))


def _model_and_distortion(path: Path, values: Mapping[str, Any]) -> tuple[str, tuple[float, ...]]:
    """The model and its OpenCV coefficients; the model is inferred from their count if absent."""
    distortion = tuple(values.get("distortion", ()))
    model = values.get("model")
    if model is None:
        model = "PINHOLE" if not any(distortion) else "OPENCV"
        model = "FULL_OPENCV" if len(distortion) > 4 else model
    if model in ("PINHOLE", "SIMPLE_PINHOLE") and not any(distortion):
        distortion = ()  # an all-zero list is no distortion
    if len(distortion) not in _DISTORTION_COUNTS[model]:
        counts = " or ".join(str(c) for c in _DISTORTION_COUNTS[model])
        raise InputError(
            path, f"model {model} takes {counts} distortion coefficients, got {len(distortion)}"
        )
    if model == "FULL_OPENCV":
        distortion = distortion + (0.0,) * (8 - len(distortion))
    return model, distortion


# Depth units a TUM-style folder may hold (units per metre), and what they are called.
DEPTH_UNITS = {5000.0: "1/5000 m, TUM's", 1000.0: "millimetres", 1.0: "metres"}
PLAUSIBLE_MEDIAN_M = (0.1, 20.0)  # an indoor RGB-D camera's median depth lies well inside


def _check_depth_unit(path: Path, factor: float) -> None:
    """Refuses a depth factor that puts the median depth of the frame at ``path`` where no
    RGB-D camera sees, naming the unit that would fit."""
    raw = imageio.read_depth_u16(path)
    valid = raw[raw > 0]
    if not valid.size:
        return
    median = float(np.median(valid))
    low, high = PLAUSIBLE_MEDIAN_M
    if low <= median / factor <= high:
        return
    # The unit that puts the median nearest a room's typical 2 m, if any puts it in a room.
    fits = sorted((abs(np.log(median / f / 2.0)), f) for f in DEPTH_UNITS
                  if 0.3 <= median / f <= 10.0)  # fmt: skip
    hint = (
        f"; it looks like {DEPTH_UNITS[fits[0][1]]} (depth_factor {fits[0][1]:g})" if fits else ""
    )
    raise InputError(
        path,
        f"median depth {median:g} units is {median / factor:.3g} m at depth_factor {factor:g}"
        f"{hint}: set depth_factor in intrinsics.yaml or reader.depth_factor in the config",
    )


def _depth_factor(folder: Path, flag: float | None, settings: Mapping[str, Any]) -> float:
    if flag is not None:
        return _setting("depth_factor", flag, lambda p: InputError(folder, f"depth factor: {p}"))
    return float(settings.get("depth_factor", DEFAULT_DEPTH_FACTOR))


def _boxes_by_image(path: Path, instances: Mapping, rgb_files: list[Path]) -> dict[str, tuple]:
    """Raw boxes by rgb file name from an AVD-style ``annotations.json``; {} without one."""
    if not path.is_file():
        return {}
    by_name = {p.name: p.name for p in rgb_files} | {p.stem: p.name for p in rgb_files}
    out = {}
    for image, entry in read_avd_annotations(path, instances).items():
        if image not in by_name:
            raise InputError(path, f"{image} is annotated but is not an image of rgb.txt")
        out[by_name[image]] = entry["boxes"]
    return out
