"""Opening a sequence folder: which format it is, and the reader that parses it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mapping.avd import read_avd
from mapping.errors import InputError
from mapping.sequence import Sequence
from mapping.tum import read_tum

FORMATS = ("avd", "tum")
_EXPECTED = "expected an AVD scene folder (with jpg_rgb/) or a TUM folder (with rgb.txt, depth.txt)"
_COMMON_OPTIONS = ("resize_width", "undistort")
_TUM_OPTIONS = (
    *_COMMON_OPTIONS,
    "association_tolerance_s",
    "depth_factor",
    "intrinsics_path",
    "intrinsics_override",
)


def detect_format(folder: str | Path) -> str:
    """``"avd"`` for a folder with ``jpg_rgb/``, ``"tum"`` for one with rgb.txt and depth.txt."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, f"does not exist; {_EXPECTED}")
    from mapping.rosbag import is_bag

    if is_bag(folder):
        raise InputError(
            folder, "is a ROS bag: make it a folder first with `ssod import BAG --out DIR`"
        )
    if not folder.is_dir():
        raise InputError(folder, f"is a file, not a folder; {_EXPECTED}")
    if (folder / "jpg_rgb").is_dir():
        return "avd"
    if (folder / "rgb.txt").is_file() and (folder / "depth.txt").is_file():
        return "tum"
    if not any(folder.iterdir()):
        raise InputError(folder, f"folder is empty; {_EXPECTED}")
    raise InputError(folder, f"unknown layout; {_EXPECTED}")


def open_sequence(path: str | Path, format: str = "auto", **options: Any) -> Sequence:
    """The sequence at ``path``, read by the reader of ``format`` (``auto``, ``avd`` or ``tum``).

    ``resize_width`` and ``undistort`` go to every reader; TUM's own options
    (``association_tolerance_s``, ``depth_factor``, ``intrinsics_path``, ``intrinsics_override``)
    are ignored for AVD. Unknown option names raise TypeError.
    """
    unknown = sorted(set(options) - set(_TUM_OPTIONS))
    if unknown:
        raise TypeError(f"open_sequence got unknown options {unknown}")
    if format == "auto":
        format = detect_format(path)
    if format == "avd":
        return read_avd(path, **{k: v for k, v in options.items() if k in _COMMON_OPTIONS})
    if format == "tum":
        return read_tum(path, **options)
    raise InputError(path, f"unknown format {format!r} (expected auto, {' or '.join(FORMATS)})")
