"""Writes a rendered capture in AVD's scene layout plus TUM's text files, beside each other.

One folder serves both readers: ``jpg_rgb/``, ``high_res_depth/`` (mm), ``annotations.json``,
``image_structs.mat`` and ``cameras.txt`` for AVD; ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
and ``intrinsics.yaml`` for TUM. Both lists point at the same images: the intrinsics file tells the
TUM reader the depth is in millimetres (``depth_factor: 1000``) instead of TUM's usual 1/5000 m,
which halves the disk a world takes. Extras of ours:
``instance_masks/`` (uint16 instance ids) and ``box_visibility.json``.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import scipy.io
import yaml

from mapping import imageio
from mapping.camera import CameraModel
from mapping.geometry import inverse, xyz_quat_xyzw_from_T
from mapping.trajectory import write_tum

DEPTH_FACTOR = 1000.0  # AVD's millimetres, declared to the TUM reader in intrinsics.yaml
TUM_DEPTH_OFFSET_S = 0.004  # depth stamped a little after rgb, as real drivers do
AVD_SCALE_MM = 271.8  # millimetres per reconstruction unit in image_structs.mat


def image_name(world: int, scan: int, kind: str, index: int) -> str:
    """AVD's 15-digit image name (without extension), ending in the rgb code ``01``."""
    return f"{world % 1000:03d}{scan:d}{0 if kind == 'grid' else 1}{index:06d}0101"


def difficulty(visibility: float, small: bool) -> int:
    """AVD-style difficulty, 1 (fully seen) .. 5 (mostly hidden); small boxes one harder."""
    level = 5 - int(np.searchsorted([0.25, 0.5, 0.7, 0.9], visibility, side="right"))
    return min(5, level + int(small))


class SceneWriter:
    """Collects the frames of one capture and writes them in both layouts."""

    def __init__(self, folder: Path, camera: CameraModel, jpeg_quality: int, timestamp0_s: float):
        self.folder = folder
        self.camera = camera
        self.jpeg_quality = jpeg_quality
        self.timestamp0_s = timestamp0_s
        for sub in ("jpg_rgb", "high_res_depth", "instance_masks"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        self.names: list[str] = []
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []
        self.annotations: dict[str, dict] = {}
        self.visibility: dict[str, list[float]] = {}

    def add(self, name, timestamp_s, T_world_cam, rgb, depth_m, instance, boxes) -> None:
        """One frame: uint8 rgb, float32 depth (m, quantised), uint16 mask, AVD box rows."""
        stem = name[:13]
        imageio.write_jpg(self.folder / "jpg_rgb" / f"{name}.jpg", rgb, self.jpeg_quality)
        mm = np.round(depth_m * DEPTH_FACTOR).astype(np.uint16)
        imageio.write_png(self.folder / "high_res_depth" / f"{stem}03.png", mm)
        imageio.write_png(self.folder / "instance_masks" / f"{stem}05.png", instance)
        self.names.append(name)
        self.times.append(self.timestamp0_s + timestamp_s)
        self.poses.append(T_world_cam)
        self.annotations[f"{name}.jpg"] = {"bounding_boxes": [b[:6] for b in boxes]}
        self.visibility[f"{name}.jpg"] = [round(float(b[6]), 4) for b in boxes]

    def finish(self, moves: tuple[dict[str, int], ...] | None) -> None:
        """Write the per-scene files: pointers, poses, camera and TUM's lists."""
        for i, name in enumerate(self.names):
            entry = self.annotations[f"{name}.jpg"]
            links = moves[i] if moves is not None else self._video_links(i)
            for move in ("forward", "backward", "left", "right", "rotate_cw", "rotate_ccw"):
                target = links.get(move)
                entry[move] = f"{self.names[target]}.jpg" if target is not None else ""
        imageio.atomic_write_text(self.folder / "annotations.json", json.dumps(self.annotations))
        imageio.atomic_write_text(self.folder / "box_visibility.json", json.dumps(self.visibility))
        self._write_image_structs()
        self._write_cameras_txt()
        self._write_tum()

    def _video_links(self, i: int) -> dict[str, int]:
        links = {}
        if i + 1 < len(self.names):
            links["forward"] = i + 1
        if i > 0:
            links["backward"] = i - 1
        return links

    def _write_image_structs(self) -> None:
        fields = [
            "image_name", "t", "R", "world_pos", "direction", "quat",
            "scaled_world_pos", "image_id", "camera_id", "cluster_id",
        ]  # fmt: skip
        structs = np.zeros((len(self.names),), dtype=[(f, object) for f in fields])
        for i, (name, T_world_cam) in enumerate(zip(self.names, self.poses)):
            T_cam_world = inverse(T_world_cam)
            R = T_cam_world[:3, :3]
            t_units = T_cam_world[:3, 3] * 1000.0 / AVD_SCALE_MM
            world_pos = -R.T @ t_units
            _, q = xyz_quat_xyzw_from_T(T_cam_world)
            structs[i] = (
                f"{name}.jpg",
                t_units.reshape(3, 1),
                R,
                world_pos.reshape(3, 1),
                T_world_cam[:3, 2].reshape(3, 1),
                np.array([q[3], q[0], q[1], q[2]]),
                (world_pos * AVD_SCALE_MM).reshape(3, 1),
                float(i + 1),
                1.0,
                0.0,
            )
        buffer = io.BytesIO()
        scipy.io.savemat(
            buffer, {"image_structs": structs, "scale": AVD_SCALE_MM}, do_compression=True
        )
        data = bytearray(buffer.getvalue())
        # The MAT header's 116 text bytes carry the creation time: fix them, so worlds are
        # byte-identical for the same seed.
        data[:116] = b"MATLAB 5.0 MAT-file, written by ssod synth".ljust(116)
        imageio.atomic_write_bytes(self.folder / "image_structs.mat", bytes(data))

    def _write_cameras_txt(self) -> None:
        k = self.camera.intrinsics
        params = " ".join(repr(float(p)) for p in self.camera.colmap_params())
        text = (
            "# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            "# Number of cameras: 1\n"
            f"1 {self.camera.model} {k.width} {k.height} {params}\n"
        )
        imageio.atomic_write_text(self.folder / "cameras.txt", text)

    def _write_tum(self) -> None:
        header = "# written by ssod synth\n# timestamp filename\n"
        rgb = [f"{t:.6f} jpg_rgb/{n}.jpg" for t, n in zip(self.times, self.names)]
        depth = [
            f"{t + TUM_DEPTH_OFFSET_S:.6f} high_res_depth/{n[:13]}03.png"
            for t, n in zip(self.times, self.names)
        ]
        imageio.atomic_write_text(self.folder / "rgb.txt", header + "\n".join(rgb) + "\n")
        imageio.atomic_write_text(self.folder / "depth.txt", header + "\n".join(depth) + "\n")
        # The poses carry the timestamps exactly as rgb.txt does, so every frame finds its own.
        times = [float(f"{t:.6f}") for t in self.times]
        write_tum(self.folder / "groundtruth.txt", times, self.poses)
        k = self.camera.intrinsics
        intrinsics = {
            "width": k.width,
            "height": k.height,
            "fx": k.fx,
            "fy": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "model": self.camera.model,
            "distortion": list(self.camera.distortion),
            "depth_factor": DEPTH_FACTOR,
        }
        imageio.atomic_write_text(self.folder / "intrinsics.yaml", yaml.safe_dump(intrinsics))
