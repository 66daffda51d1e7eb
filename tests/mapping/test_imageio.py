from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from mapping import imageio
from tests.mapping.builders import depth_image, raises_input_error, rgb_image


def test_png_round_trip_keeps_rgb_order(tmp_path):
    rgb = rgb_image()
    rgb[0, 0] = (255, 0, 0)
    imageio.write_png(tmp_path / "a.png", rgb)
    back = imageio.read_rgb(tmp_path / "a.png")
    assert back.dtype == np.uint8 and back.shape == rgb.shape
    np.testing.assert_array_equal(back, rgb)
    # OpenCV itself sees the red pixel as BGR: the file is a normal PNG.
    assert tuple(cv2.imread(str(tmp_path / "a.png"))[0, 0]) == (0, 0, 255)


def test_jpg_round_trip_is_close(tmp_path):
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = (200, 30, 60)
    imageio.write_jpg(tmp_path / "a.jpg", rgb, quality=98)
    back = imageio.read_rgb(tmp_path / "a.jpg")
    assert back.shape == rgb.shape
    assert np.abs(back[4:20, 2:12].astype(int) - rgb[4:20, 2:12]).max() <= 6


def test_grayscale_is_stacked_to_three_channels(tmp_path):
    gray = np.arange(24 * 32, dtype=np.uint8).reshape(24, 32)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    back = imageio.read_rgb(tmp_path / "g.png")
    assert back.shape == (24, 32, 3)
    for c in range(3):
        np.testing.assert_array_equal(back[:, :, c], gray)


def test_depth_round_trip(tmp_path):
    depth = depth_image(value=65535)
    depth[3, 4] = 1234
    imageio.write_png(tmp_path / "d.png", depth)
    back = imageio.read_depth_u16(tmp_path / "d.png")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, depth)


def test_jpeg_with_trailing_zero_padding_reads(tmp_path):
    imageio.write_jpg(tmp_path / "a.jpg", rgb_image())
    with open(tmp_path / "a.jpg", "ab") as f:
        f.write(b"\x00" * 300)
    assert imageio.read_rgb(tmp_path / "a.jpg").shape == (24, 32, 3)


def test_missing_image(tmp_path):
    with raises_input_error(tmp_path / "nope.png", match="does not exist"):
        imageio.read_rgb(tmp_path / "nope.png")
    with raises_input_error(tmp_path / "nope.png", match="does not exist"):
        imageio.read_depth_u16(tmp_path / "nope.png")


def test_unreadable_image(tmp_path):
    path = tmp_path / "junk.png"
    path.write_bytes(b"this is not an image at all")
    with raises_input_error(path, match="not a readable image"):
        imageio.read_rgb(path)


def test_empty_image_file(tmp_path):
    path = tmp_path / "empty.jpg"
    path.write_bytes(b"")
    with raises_input_error(path, match="empty"):
        imageio.read_rgb(path)


def test_truncated_jpeg(tmp_path):
    path = tmp_path / "cut.jpg"
    imageio.write_jpg(path, rgb_image((64, 48)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with raises_input_error(path, match="truncated JPEG"):
        imageio.read_rgb(path)


def test_truncated_png(tmp_path):
    path = tmp_path / "cut.png"
    imageio.write_png(path, rgb_image((64, 48)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with raises_input_error(path, match="truncated PNG"):
        imageio.read_rgb(path)


def test_truncated_depth_png(tmp_path):
    path = tmp_path / "cut.png"
    imageio.write_png(path, depth_image((64, 48)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with raises_input_error(path, match="truncated PNG"):
        imageio.read_depth_u16(path)


def test_depth_that_is_not_16_bit(tmp_path):
    path = tmp_path / "d.png"
    imageio.write_png(path, rgb_image())
    with raises_input_error(path, match=r"not 16-bit.*\(got uint8, 3 channels\)"):
        imageio.read_depth_u16(path)


def test_depth_that_is_8_bit_single_channel(tmp_path):
    path = tmp_path / "d.png"
    imageio.write_png(path, np.zeros((4, 5), np.uint8))
    with raises_input_error(path, match=r"\(got uint8, 1 channel\)"):
        imageio.read_depth_u16(path)


def test_folder_instead_of_image(tmp_path):
    with raises_input_error(tmp_path, match="folder"):
        imageio.read_rgb(tmp_path)


def test_writers_reject_wrong_arrays(tmp_path):
    with pytest.raises(ValueError):
        imageio.write_png(tmp_path / "f.png", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError):
        imageio.write_jpg(tmp_path / "f.jpg", np.zeros((4, 4), np.uint8))
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    imageio.atomic_write_text(path, "first\n")
    imageio.atomic_write_text(path, "second\n")
    assert path.read_text() == "second\n"
    imageio.atomic_write_bytes(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert [p.name for p in path.parent.iterdir()] == ["a.txt"]


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.txt"
    imageio.atomic_write_text(path, "old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        imageio.atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_write_honours_umask(tmp_path):
    imageio.atomic_write_text(tmp_path / "a.txt", "x")
    old = os.umask(0)
    os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~old
