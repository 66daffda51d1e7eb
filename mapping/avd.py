"""The Active Vision Dataset reader: one scene folder (e.g. ``Home_001_1/``) as a ``Sequence``.

AVD is a grid scan, not a video: the view graph comes from the move pointers of
``annotations.json``; poses from COLMAP's ``image_structs.mat``; the camera from ``cameras.txt``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from mapping.annotations import adjacency_from_moves, read_avd_annotations, read_instance_map
from mapping.camera import CameraModel
from mapping.errors import InputError
from mapping.geometry import inverse, make_T, rigidity_problem
from mapping.sequence import FrameRecord, Sequence

DEPTH_SCALE_M = 1.0 / 1000.0  # AVD depth is uint16 millimetres


def read_avd(
    folder: str | Path, *, resize_width: int | None = None, undistort: bool = True
) -> Sequence:
    """An AVD scene folder as a ``Sequence``; every file is checked now, images read lazily."""
    folder = _checked_folder(folder)
    images = _images(folder / "jpg_rgb")
    depths = [_depth_path(folder, image) for image in images]
    camera = read_cameras_txt(folder / "cameras.txt")
    mat = folder / "image_structs.mat"
    poses = read_image_structs(mat) if mat.exists() else {}
    instances = read_instance_map(folder)
    annotations_path = folder / "annotations.json"
    has_annotations = annotations_path.is_file()
    annotations = read_avd_annotations(annotations_path, instances) if has_annotations else {}
    # Annotations and structs name images with or without ".jpg": accept both.
    index_of = {p.name: i for i, p in enumerate(images)} | {p.stem: i for i, p in enumerate(images)}
    adjacency = adjacency_from_moves(annotations, index_of, annotations_path)
    boxes = {index_of[name]: entry["boxes"] for name, entry in annotations.items()}
    records = [
        FrameRecord(
            name=image.stem,
            timestamp=float(i),  # AVD has no capture times; the index keeps frames ordered
            rgb_path=image,
            depth_path=depth,
            depth_scale_m=DEPTH_SCALE_M,
            T_world_cam=poses.get(image.stem),
            boxes=boxes.get(i, ()),
        )
        for i, (image, depth) in enumerate(zip(images, depths))
    ]
    return Sequence(
        path=folder,
        format="avd",
        records=records,
        camera=camera,
        adjacency=adjacency,
        instances=instances,
        has_annotations=has_annotations,
        resize_width=resize_width,
        undistort=undistort,
    )


def depth_name(image_name: str) -> str:
    """The depth file of an AVD image: ``000110000010101.jpg`` -> ``000110000010103.png``."""
    return Path(image_name).stem[:13] + "03.png"


def read_cameras_txt(path: str | Path) -> CameraModel:
    """The first camera of a COLMAP ``cameras.txt`` (``ID MODEL WIDTH HEIGHT PARAMS...``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "does not exist (an AVD scene folder has cameras.txt)")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    for n, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 4:
            raise InputError(path, "expected 'ID MODEL WIDTH HEIGHT PARAMS...'", line=n)
        _, model, width, height, *params = fields
        try:
            w, h, values = int(width), int(height), [float(p) for p in params]
        except ValueError:
            raise InputError(path, "width and height must be integers, params numbers", n) from None
        if w <= 0 or h <= 0 or not np.all(np.isfinite(values)):
            raise InputError(path, "width and height must be positive, params finite", line=n)
        try:
            return CameraModel.from_colmap(model, w, h, values)
        except ValueError as e:
            raise InputError(path, str(e), line=n) from None
    raise InputError(path, "no camera line")


def read_image_structs(path: str | Path) -> dict[str, np.ndarray | None]:
    """``T_world_cam`` (metres) per image stem from AVD's ``image_structs.mat``; None: no pose.

    The file holds COLMAP's ``X_cam = R X_world + t`` in reconstruction units and ``scale``
    (reconstruction units to millimetres).
    """
    path = Path(path)
    try:
        mat = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    # scipy raises IndexError, ValueError, MatReadError, zlib errors... for a bad file.
    except Exception as e:  # noqa: BLE001
        raise InputError(path, f"not a readable MATLAB file ({type(e).__name__}: {e})") from None
    for key in ("image_structs", "scale"):
        if key not in mat:
            raise InputError(path, f"no variable {key!r}")
    scale = _scale(path, mat["scale"])
    structs = mat["image_structs"]
    # squeeze_me turns a one-element struct array into a bare struct.
    structs = structs.ravel() if isinstance(structs, np.ndarray) else [structs]
    poses: dict[str, np.ndarray | None] = {}
    for k, struct in enumerate(structs):
        name = _image_name(path, k, struct)
        if name in poses:
            raise InputError(path, f"image {name} appears twice in image_structs")
        poses[name] = _pose(path, name, struct, scale)
    return poses


def _checked_folder(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder does not exist")
    if not folder.is_dir():
        raise InputError(folder, "is a file, not an AVD scene folder")
    return folder


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError(folder, "folder does not exist (an AVD scene has jpg_rgb/)")
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".jpg" and p.is_file())
    if not images:
        raise InputError(folder, "no .jpg images")
    return images


def _depth_path(folder: Path, image: Path) -> Path:
    path = folder / "high_res_depth" / depth_name(image.name)
    if not path.is_file():
        raise InputError(path, f"depth of {image.name} does not exist")
    return path


def _scale(path: Path, raw) -> float:
    if np.size(raw) != 1:
        raise InputError(path, f"scale has {np.size(raw)} values, not one number")
    try:
        scale = float(np.asarray(raw, dtype=np.float64).reshape(()))
    except (TypeError, ValueError):
        raise InputError(path, f"scale is {type(raw).__name__} {raw!r}, not a number") from None
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(path, f"scale is {scale}, not a positive number")
    return scale


def _image_name(path: Path, k: int, struct) -> str:
    name = getattr(struct, "image_name", None)
    if not isinstance(name, str) or not name:
        raise InputError(path, f"image_structs({k + 1}) has no image_name")
    return Path(name).stem


def _pose(path: Path, name: str, struct, scale: float) -> np.ndarray | None:
    try:
        R = np.asarray(getattr(struct, "R", []), dtype=np.float64)
        t = np.asarray(getattr(struct, "t", []), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"image {name}: R or t is not numeric") from None
    if R.size == 0 or t.size == 0:
        return None  # AVD leaves R, t empty for images COLMAP did not register
    if R.shape != (3, 3) or t.size != 3:
        raise InputError(path, f"image {name}: R is {R.shape} and t {t.shape}, not 3x3 and 3")
    T_cam_world = make_T(R, t.reshape(3) * scale / 1000.0)
    problem = rigidity_problem(T_cam_world)
    if problem:
        raise InputError(path, f"image {name}: R, t is not a rigid pose: {problem}")
    return inverse(T_cam_world)
