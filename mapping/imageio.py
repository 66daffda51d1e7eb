"""Reading and writing images with one-line errors, and atomic file writes.

Every reader here raises ``InputError`` naming the file for a missing, unreadable, truncated or
wrongly typed image, so the CLI can report it in one line; every writer replaces its target
atomically, so a crash never leaves a half-written file behind.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from mapping.errors import NO_SPACE, NO_SPACE_PROBLEM, InputError

_JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Some writers pad a JPEG after its end marker; allow that much slack before calling it cut.
_JPEG_TRAILER_SLACK = 16


def read_rgb(path: str | Path) -> np.ndarray:
    """The image at ``path`` as uint8 HxWx3 in RGB order (grayscale is stacked to 3 channels)."""
    # IMREAD_COLOR_RGB stacks grayscale, drops alpha and reduces 16-bit to 8-bit in the decoder.
    return _decode(Path(path), cv2.IMREAD_COLOR_RGB)


def read_depth_u16(path: str | Path) -> np.ndarray:
    """The depth image at ``path`` as uint16 HxW, its integer units untouched."""
    path = Path(path)
    depth = _decode(path, cv2.IMREAD_UNCHANGED)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    channels = 1 if depth.ndim == 2 else depth.shape[2]
    if depth.dtype != np.uint16 or channels != 1:
        plural = "" if channels == 1 else "s"
        raise InputError(
            path,
            f"depth is not 16-bit single-channel (got {depth.dtype}, {channels} channel{plural})",
        )
    return depth


def write_jpg(path: str | Path, rgb: np.ndarray, quality: int = 95) -> None:
    """Write a uint8 HxWx3 RGB image as JPEG, atomically."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_jpg takes uint8 HxWx3 RGB, got {rgb.dtype} {rgb.shape}")
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    _write_encoded(Path(path), ".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])


def write_png(path: str | Path, array: np.ndarray) -> None:
    """Write uint8 HxWx3 RGB, uint8 HxW or uint16 HxW as PNG (lossless), atomically."""
    if array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        array = cv2.cvtColor(np.ascontiguousarray(array), cv2.COLOR_RGB2BGR)
    elif array.dtype not in (np.uint8, np.uint16) or array.ndim != 2:
        raise ValueError(
            f"write_png takes uint8 HxWx3 RGB or uint8/uint16 HxW, got {array.dtype} {array.shape}"
        )
    _write_encoded(Path(path), ".png", np.ascontiguousarray(array), [])


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (no newline translation)."""
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, then a rename.

    The temporary file sits beside the target because ``os.replace`` is only atomic within one
    file system. Missing parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    # os.open with 0o666 honours the umask, unlike mkstemp's 0o600.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in NO_SPACE:
            raise InputError(path, NO_SPACE_PROBLEM) from None
        raise


@contextmanager
def folder_written_whole(out: Path, what: str = "") -> Iterator[Path]:
    """A temporary folder beside ``out`` to write into, renamed to ``out`` when the block ends
    and removed if it raises (Ctrl-C included): no half-written folder ever stands at ``out``.
    ``out`` must not exist or be an empty folder."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, f"already exists and is not empty; choose another {what or 'folder'}")
    partial = out.with_name(f".{out.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()
    partial.rename(out)


def _write_encoded(path: Path, ext: str, array: np.ndarray, params: list[int]) -> None:
    ok, buffer = cv2.imencode(ext, array, params)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image as {ext}")
    atomic_write_bytes(path, buffer.tobytes())


def _decode(path: Path, flags: int) -> np.ndarray:
    data = _read_bytes(path)
    problem = _truncation_problem(data)
    if problem:
        raise InputError(path, problem)
    # imdecode on the bytes already read: one read per image, and non-ASCII paths work everywhere.
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise InputError(path, "not a readable image (OpenCV could not decode it)")
    return image


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise InputError(path, "file does not exist")
    if path.is_dir():
        raise InputError(path, "is a folder, not an image file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    if not data:
        raise InputError(path, "file is empty")
    return data


def _truncation_problem(data: bytes) -> str | None:
    """Why the file's trailer says it was cut short, or None (also for formats not checked)."""
    if data.startswith(_JPEG_MAGIC):
        tail = data.rstrip(b"\x00")[-_JPEG_TRAILER_SLACK:]
        # FF D9 cannot occur inside entropy-coded data (FF is always stuffed), so finding it at
        # the very end means the image is complete.
        if _JPEG_EOI not in tail:
            return "truncated JPEG (no end-of-image marker FF D9 at the end of the file)"
    elif data.startswith(_PNG_MAGIC) and b"IEND" not in data[-12:]:
        return "truncated PNG (no IEND chunk at the end of the file)"
    return None


def data_lines(path: str | Path):
    """``(line number, stripped line)`` of a text file, skipping blank lines and # comments."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield n, stripped
