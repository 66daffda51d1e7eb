"""Tiny TUM and AVD sequences written into a temporary folder, and the checks tests share."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import yaml
from scipy.spatial.transform import Rotation

from mapping.errors import InputError
from mapping.geometry import make_T, xyz_quat_xyzw_from_T
from mapping.imageio import write_jpg, write_png

SIZE = (32, 24)  # width, height: small enough that a whole test folder runs in seconds


def rgb_image(size: tuple[int, int] = SIZE, seed: int = 0) -> np.ndarray:
    w, h = size
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def depth_image(size: tuple[int, int] = SIZE, value: int = 5000) -> np.ndarray:
    w, h = size
    depth = np.full((h, w), value, dtype=np.uint16)
    depth[0, 0] = 0  # one invalid pixel, as real sensors have many
    return depth


def pose(angle_rad: float = 0.0, xyz=(0.0, 0.0, 0.0), axis=(0.3, -0.5, 0.8)) -> np.ndarray:
    """A rigid ``T_world_cam``: rotation by ``angle_rad`` about ``axis``, then ``xyz``."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return make_T(Rotation.from_rotvec(axis * angle_rad).as_matrix(), np.asarray(xyz, float))


def tum_pose_line(t: float, pose_world_cam: np.ndarray) -> str:
    xyz, q = xyz_quat_xyzw_from_T(pose_world_cam)
    return " ".join(f"{v:.17g}" for v in (t, *xyz, *q))


def write_tum(
    folder: Path,
    *,
    rgb_times: Sequence[float] = (0.0, 0.1, 0.2, 0.3),
    depth_times: Sequence[float] | None = None,
    size: tuple[int, int] = SIZE,
    depth_size: tuple[int, int] | None = None,
    depth_value: int = 5000,
    groundtruth: Sequence[tuple[float, np.ndarray]] | None = None,
    intrinsics: Mapping | None = None,
    annotations: Mapping | None = None,
) -> Path:
    """A TUM folder: PNG images named by timestamp, rgb.txt, depth.txt and optional extras."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "rgb").mkdir(exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    depth_times = rgb_times if depth_times is None else depth_times
    rgb_lines = ["# color images", "# timestamp filename"]
    for k, t in enumerate(rgb_times):
        write_png(folder / "rgb" / f"{t:.6f}.png", rgb_image(size, seed=k))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    depth_lines = ["# depth maps", ""]
    for t in depth_times:
        write_png(folder / "depth" / f"{t:.6f}.png", depth_image(depth_size or size, depth_value))
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    write_lines(folder / "rgb.txt", rgb_lines)
    write_lines(folder / "depth.txt", depth_lines)
    if groundtruth is not None:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        write_lines(
            folder / "groundtruth.txt", lines + [tum_pose_line(t, T) for t, T in groundtruth]
        )
    if intrinsics is not None:
        (folder / "intrinsics.yaml").write_text(yaml.safe_dump(dict(intrinsics)))
    if annotations is not None:
        (folder / "annotations.json").write_text(json.dumps(annotations))
    return folder


def avd_name(k: int) -> str:
    """A 15-digit AVD image name (ending in 01, the rgb camera's code)."""
    return f"00011000{k:05d}01"


def write_avd(
    folder: Path,
    *,
    n: int = 3,
    size: tuple[int, int] = SIZE,
    camera_line: str | None = None,
    structs: Sequence[tuple[str, np.ndarray | None, np.ndarray | None]] | None = None,
    scale: float = 1.0,
    annotations: Mapping | None = None,
    instance_map: str | None = None,
) -> Path:
    """An AVD scene folder with ``n`` images, cameras.txt and the optional mat/annotations."""
    w, h = size
    (folder / "jpg_rgb").mkdir(parents=True, exist_ok=True)
    (folder / "high_res_depth").mkdir(exist_ok=True)
    for k in range(n):
        write_jpg(folder / "jpg_rgb" / f"{avd_name(k)}.jpg", rgb_image(size, seed=k))
        write_png(folder / "high_res_depth" / f"{avd_name(k)[:13]}03.png", depth_image(size, 1500))
    if camera_line is None:
        camera_line = f"1 PINHOLE {w} {h} 30 30 {w / 2} {h / 2}"
    lines = ["# Camera list with one line of data per camera:", "# Number of cameras: 1"]
    write_lines(folder / "cameras.txt", [*lines, camera_line])
    if structs is not None:
        write_image_structs(folder / "image_structs.mat", structs, scale)
    if annotations is not None:
        (folder / "annotations.json").write_text(json.dumps(annotations))
    if instance_map is not None:
        (folder / "instance_id_map.txt").write_text(instance_map)
    return folder


def colmap_rotation_translation(
    pose_world_cam: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's ``R, t`` (``X_cam = R X_world + t``, reconstruction units) of a metric pose."""
    R = pose_world_cam[:3, :3].T
    t_m = -R @ pose_world_cam[:3, 3]
    return R, t_m * 1000.0 / scale


def write_image_structs(
    path: Path, structs: Sequence[tuple[str, np.ndarray | None, np.ndarray | None]], scale: float
) -> None:
    """``image_structs.mat`` as AVD has it: a struct array (name, R, t, ...) and ``scale``."""
    dtype = [("image_name", "O"), ("R", "O"), ("t", "O"), ("world_pos", "O")]
    array = np.zeros((1, len(structs)), dtype=dtype)
    for k, (name, R, t) in enumerate(structs):
        R = np.zeros((0, 0)) if R is None else np.asarray(R, float)
        t = np.zeros((0, 0)) if t is None else np.asarray(t, float).reshape(3, 1)
        world = np.zeros((0, 0)) if R.size == 0 or t.size == 0 else -R.T @ t
        array[0, k] = (name, R, t, world)
    scipy.io.savemat(path, {"image_structs": array, "scale": float(scale)})


def avd_entry(boxes=(), **moves: str) -> dict:
    """One image's entry of an AVD ``annotations.json``."""
    entry = {m: "" for m in ("forward", "backward", "left", "right", "rotate_cw", "rotate_ccw")}
    entry.update(moves)
    entry["bounding_boxes"] = [list(b) for b in boxes]
    return entry


def write_lines(path: Path, lines: Sequence[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


@contextmanager
def raises_input_error(path: Path | str, line: int | None = None, match: str | None = None):
    """Assert that the block raises a one-line InputError naming ``path`` (and ``line``)."""
    path = Path(path)
    with pytest.raises(InputError, match=match) as excinfo:
        yield excinfo
    error, message = excinfo.value, str(excinfo.value)
    assert error.path == path, message
    assert message.startswith(str(path)), message
    if line is not None:
        assert error.line == line, message
        assert message.startswith(f"{path}:{line}: "), message
    assert "\n" not in message, "errors must be one line"
