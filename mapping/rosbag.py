"""Robot logs: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and MCAP files, read through the
pure-Python ``rosbags`` library (no ROS installed) and written out as a TUM folder.

``import_bag(BAG, OUT)`` streams the log once: colour and depth images (``sensor_msgs/Image``
or ``CompressedImage``, ``compressedDepth`` included) go to ``rgb/`` and ``depth/`` as PNGs
listed in ``rgb.txt`` and ``depth.txt`` by their header stamps; the camera-info message gives
``intrinsics.yaml`` (K, the distortion model and coefficients, the depth unit); ``/tf``,
``/tf_static`` and odometry messages, where they reach the colour camera's frame, give
``groundtruth.txt``: the camera's poses in the root frame of that tree at each colour stamp.
Those poses are the robot's own (odometry, its SLAM), not ground truth: use them with
``--poses refine`` as a start, or ignore them with ``--poses estimate``. Every stage then reads
``OUT`` as the TUM folder it is; the log itself is only read.

Topics are found by type (colour and depth told apart by the image encoding) unless named.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from mapping import imageio
from mapping.errors import InputError
from mapping.geometry import T_from_xyz_quat_xyzw, interpolate_poses

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
COLOUR_ENCODINGS = {"rgb8": "RGB", "bgr8": "BGR", "rgba8": "RGBA", "bgra8": "BGRA", "mono8": "L"}
DEPTH_ENCODINGS = ("16uc1", "mono16", "32fc1")
DEPTH_FACTOR = 1000.0  # depth PNGs in millimetres
POSE_TOLERANCE_S = 0.1  # a link's stamp may lie this far outside its range
MAX_GAP_S = 1.0  # links are interpolated across gaps of at most this
# ROS distortion models as ssod's camera models (mapping/camera.py).
DISTORTION_MODELS = {"plumb_bob": "OPENCV", "rational_polynomial": "FULL_OPENCV",
                     "equidistant": "OPENCV_FISHEYE"}  # fmt: skip


@dataclass(frozen=True)
class BagTopics:
    """The topics an import reads: colour, depth and camera info, and the pose sources
    (``poses``: odometry topics and /tf, /tf_static; empty = no poses)."""

    rgb: str
    depth: str
    info: str | None
    poses: tuple[str, ...] = ()


@dataclass(frozen=True)
class BagImport:
    """What an import wrote: frames of each stream, whether poses were found, the topics."""

    out: Path
    rgb_frames: int
    depth_frames: int
    posed_frames: int
    topics: BagTopics


def is_bag(path: str | Path) -> bool:
    """A ROS 1 ``.bag``, an ``.mcap`` or ``.db3`` file, or a ROS 2 bag folder (with
    metadata.yaml)."""
    path = Path(path)
    return (path.is_file() and path.suffix in (".bag", ".mcap", ".db3")) or (
        path.is_dir() and (path / "metadata.yaml").is_file()
    )


def import_bag(
    bag: str | Path,
    out: str | Path,
    rgb_topic: str | None = None,
    depth_topic: str | None = None,
    info_topic: str | None = None,
    with_poses: bool = True,
) -> BagImport:
    """The log ``bag`` as a TUM folder ``out`` (which must not exist or be empty)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag, out = Path(bag), Path(out)
    try:
        with imageio.folder_written_whole(out, "--out") as partial:
            # The ROS 2 types stand in for a log that embeds no message definitions.
            typestore = get_typestore(Stores.ROS2_HUMBLE)
            with AnyReader(_bag_paths(bag), default_typestore=typestore) as reader:
                topics = _topics(reader, bag, rgb_topic, depth_topic, info_topic, with_poses)
                result = _write_tum(reader, bag, partial, topics)
    except (AnyReaderError, *_reader_errors()) as err:
        raise InputError(bag, f"not a readable ROS bag or MCAP file ({err})") from None
    return BagImport(out, *result, topics)


def _reader_errors() -> tuple[type[Exception], ...]:
    """What rosbags raises on a damaged log, on opening it or on any message read later."""
    from rosbags.rosbag1 import ReaderError as Ros1Error
    from rosbags.rosbag2 import ReaderError as Ros2Error
    from rosbags.serde import SerdeError

    return (Ros1Error, Ros2Error, SerdeError)


def _bag_paths(bag: Path) -> list[Path]:
    if not bag.exists():
        raise InputError(bag, "does not exist")
    if not is_bag(bag):
        raise InputError(bag, "not a ROS bag: expected a .bag, .mcap or .db3 file or a ROS 2 bag"
                              " folder (with metadata.yaml)")  # fmt: skip
    return [bag]


def _topics(reader, bag: Path, rgb, depth, info, with_poses: bool) -> BagTopics:
    by_type: dict[str, list[str]] = {}
    for c in reader.connections:
        by_type.setdefault(c.msgtype, []).append(c.topic)
    images = sorted(set(by_type.get(IMAGE, []) + by_type.get(COMPRESSED, [])))
    if rgb is None or depth is None:
        kinds = {t: _image_kind(reader, t) for t in images}
        rgb = rgb or _only(
            bag, [t for t, k in kinds.items() if k == "colour"], "colour", "--rgb-topic"
        )
        depth = depth or _only(bag, [t for t, k in kinds.items() if k == "depth"], "depth",
                               "--depth-topic")  # fmt: skip
    for topic in (rgb, depth):
        if topic not in images:
            raise InputError(bag, f"no image topic {topic!r}; image topics: {', '.join(images)}")
    infos = sorted(set(by_type.get(CAMERA_INFO, [])))
    if info is None and infos:
        info = max(infos, key=lambda t: _shared_prefix(t, rgb))  # the colour camera's own
    if info is not None and info not in infos:
        raise InputError(bag, f"no camera-info topic {info!r}; found: {', '.join(infos) or 'none'}")
    poses = (
        tuple(sorted(set(by_type.get(ODOMETRY, []) + by_type.get(TF, [])))) if with_poses else ()
    )
    return BagTopics(rgb, depth, info, poses)


def _shared_prefix(a: str, b: str) -> int:
    return len(Path(a).parent.as_posix()) if Path(b).as_posix().startswith(
        Path(a).parent.as_posix()
    ) else 0  # fmt: skip


def _only(bag: Path, topics: list[str], what: str, flag: str) -> str:
    if len(topics) == 1:
        return topics[0]
    if not topics:
        raise InputError(bag, f"no {what} image topic found; name one with {flag}")
    raise InputError(
        bag, f"several {what} image topics ({', '.join(topics)}); pick one with {flag}"
    )


def _image_kind(reader, topic: str) -> str:
    """``colour`` or ``depth`` by the first message's encoding (or compressed format)."""
    for connection, _, raw in reader.messages([c for c in reader.connections if c.topic == topic]):
        msg = reader.deserialize(raw, connection.msgtype)
        if connection.msgtype == COMPRESSED:
            compressed = msg.format.lower()
            return "depth" if "depth" in compressed or "16uc1" in compressed else "colour"
        encoding = msg.encoding.lower()
        if encoding in DEPTH_ENCODINGS:
            return "depth"
        return "colour" if encoding in COLOUR_ENCODINGS else "other"
    return "other"


def _write_tum(reader, bag: Path, folder: Path, topics: BagTopics) -> tuple[int, int, int]:
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    lists = {"rgb": [], "depth": []}
    tree, info, camera_frame, size = TransformTree(), None, None, {}
    wanted = [c for c in reader.connections if c.topic in {topics.rgb, topics.depth, topics.info,
                                                              *topics.poses}]  # fmt: skip
    for connection, _, raw in reader.messages(wanted):
        msg = reader.deserialize(raw, connection.msgtype)
        if connection.topic == topics.info:
            info = info or msg
        elif connection.msgtype == TF:
            for t in msg.transforms:
                tree.add(t.header.frame_id, t.child_frame_id, _stamp(t.header),
                         _T(t.transform.translation, t.transform.rotation),
                         static=connection.topic.endswith("tf_static"))  # fmt: skip
        elif connection.msgtype == ODOMETRY:
            tree.add(msg.header.frame_id, msg.child_frame_id, _stamp(msg.header),
                     _T(msg.pose.pose.position, msg.pose.pose.orientation))  # fmt: skip
        else:
            kind = "rgb" if connection.topic == topics.rgb else "depth"
            stamp = _stamp(msg.header)
            image = _colour(msg, bag) if kind == "rgb" else _depth_mm(msg, bag)
            size.setdefault(kind, image.shape[:2])
            if image.shape[:2] != size[kind]:
                raise InputError(bag, f"{connection.topic}: image size changes mid-log")
            name = f"{kind}/{stamp:.6f}.png"
            imageio.write_png(folder / name, image)
            lists[kind].append((stamp, name))
            camera_frame = camera_frame or (msg.header.frame_id if kind == "rgb" else None)
    _check_streams(bag, topics, lists, size)
    for kind, rows in lists.items():
        text = f"# {kind} images of {bag.name}, topic {getattr(topics, kind)}\n" + "".join(
            f"{t:.6f} {n}\n" for t, n in sorted(rows)
        )
        imageio.atomic_write_text(folder / f"{kind}.txt", text)
    imageio.atomic_write_text(folder / "intrinsics.yaml", _intrinsics_yaml(info, size["rgb"], bag))
    posed, root = _written_poses(folder, tree, camera_frame, [t for t, _ in sorted(lists["rgb"])])
    poses_from = f"{camera_frame} in {root}, the log's tf/odometry (not ground truth)"
    source = {"bag": str(bag.resolve()), "topics": dataclasses.asdict(topics),
              "poses_from": poses_from if posed else None}  # fmt: skip
    imageio.atomic_write_text(folder / "source.json", json.dumps(source, indent=2))
    return len(lists["rgb"]), len(lists["depth"]), posed


def _check_streams(bag: Path, topics: BagTopics, lists: dict, size: dict) -> None:
    for kind in ("rgb", "depth"):
        if not lists[kind]:
            raise InputError(bag, f"topic {getattr(topics, kind)} has no messages")
    if size["rgb"] != size["depth"]:
        (h, w), (dh, dw) = size["rgb"], size["depth"]
        raise InputError(bag, f"colour is {w}x{h} but depth is {dw}x{dh}: record depth"
                              " registered to colour (e.g. aligned_depth_to_color)")  # fmt: skip


def _stamp(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _T(translation, rotation) -> np.ndarray:  # noqa: N802
    return T_from_xyz_quat_xyzw(
        np.array([translation.x, translation.y, translation.z]),
        np.array([rotation.x, rotation.y, rotation.z, rotation.w]),
    )


def _colour(msg, bag: Path) -> np.ndarray:
    """uint8 HxWx3 RGB of an Image or CompressedImage message."""
    import cv2

    if hasattr(msg, "format"):
        image = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(bag, f"a compressed colour image ({msg.format}) does not decode")
        return image[:, :, ::-1].copy()
    encoding = msg.encoding.lower()
    if encoding not in COLOUR_ENCODINGS:
        raise InputError(bag, f"colour encoding {msg.encoding!r} not supported (rgb8, bgr8, ...)")
    channels = len(COLOUR_ENCODINGS[encoding])
    rows = _rows(msg, channels, bag)
    pixels = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.repeat(pixels, 3, axis=2)
    order = [2, 1, 0] if encoding.startswith("bgr") else [0, 1, 2]
    return np.ascontiguousarray(pixels[:, :, order])


def _depth_mm(msg, bag: Path) -> np.ndarray:
    """uint16 HxW depth in millimetres (0 = none) of an Image or compressedDepth message."""
    import cv2

    if hasattr(msg, "format"):
        if "32fc1" in msg.format.lower():  # inverse depth quantised into the PNG: not supported
            raise InputError(bag, f"compressed depth {msg.format!r}: record 16UC1 depth")
        data = bytes(msg.data)
        start = data.find(b"\x89PNG")  # compressedDepth puts a 12-byte header before the PNG
        image = cv2.imdecode(np.frombuffer(data[max(start, 0) :], np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint16:
            raise InputError(bag, f"a compressed depth image ({msg.format}) is not a 16-bit PNG")
        return image
    encoding = msg.encoding.lower()
    dtype = {"16uc1": "u2", "mono16": "u2", "32fc1": "f4"}.get(encoding)
    if dtype is None:
        raise InputError(bag, f"depth encoding {msg.encoding!r} not supported (16UC1, 32FC1)")
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    rows = _rows(msg, dtype.itemsize, bag)
    values = rows[:, : msg.width * dtype.itemsize].copy().view(dtype).reshape(msg.height, msg.width)
    if encoding == "32fc1":  # metres; NaN = none
        metres = np.nan_to_num(values.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(np.round(metres * DEPTH_FACTOR), 0, 65535).astype(np.uint16)
    return values.astype(np.uint16)


def _rows(msg, bytes_per_pixel: int, bag: Path) -> np.ndarray:
    """The Image message's data as (height, step) bytes, its size checked first."""
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if msg.step < msg.width * bytes_per_pixel or len(data) < msg.height * msg.step:
        raise InputError(bag, f"an image message of {msg.width}x{msg.height} ({msg.encoding}) "
                              f"holds {len(data)} bytes at a row step of {msg.step}")  # fmt: skip
    return data[: msg.height * msg.step].reshape(msg.height, msg.step)


def _intrinsics_yaml(info, size: tuple[int, int], bag: Path) -> str:
    height, width = size
    if info is None:
        raise InputError(bag, "no camera-info topic: the intrinsics are unknown; record one")
    k = np.asarray(_field(info, "k"), np.float64).reshape(3, 3)
    if (int(info.width), int(info.height)) not in ((width, height), (0, 0)):
        raise InputError(bag, f"camera info is {info.width}x{info.height} but the colour "
                              f"images are {width}x{height}")  # fmt: skip
    d = [float(v) for v in _field(info, "d")]
    model = "PINHOLE" if not any(d) else DISTORTION_MODELS.get(info.distortion_model)
    if model is None:
        raise InputError(bag, f"camera info: distortion model {info.distortion_model!r} is not"
                              f" one of {', '.join(DISTORTION_MODELS)}")  # fmt: skip
    if model == "OPENCV" and len(d) > 4 and d[4] != 0:  # plumb_bob's k3: OpenCV's 5-term form
        model = "FULL_OPENCV"
    record = {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]),
              "cy": float(k[1, 2]), "width": width, "height": height, "model": model,
              "depth_factor": DEPTH_FACTOR}  # fmt: skip
    if model != "PINHOLE":
        record["distortion"] = (
            (d[:8] if len(d) >= 8 else d[:5]) if model == "FULL_OPENCV" else d[:4]
        )
    return yaml.safe_dump(record, sort_keys=False)


def _field(msg, name: str):
    """ROS 2 names the camera-info matrices in lower case, ROS 1 in upper."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def _written_poses(folder: Path, tree: TransformTree, frame: str | None, times: list[float]):
    """``groundtruth.txt`` of the camera frame's poses in the tree's root at the colour stamps;
    (poses written, the root frame)."""
    from mapping.trajectory import write_tum  # evo and matplotlib: not on every detect_format

    if frame is None:
        return 0, None
    poses = tree.poses(frame, np.asarray(times))
    posed = sum(T is not None for T in poses)
    if posed:
        write_tum(folder / "groundtruth.txt", times, poses)
    return posed, tree.root(frame)


@dataclass
class TransformTree:
    """A tf tree: each child frame's parent and its ``T_parent_child`` over time (static
    ones for all time). ``poses(frame, times)`` is the frame in the tree's root at each time:
    each moving link interpolated between its stamps on either side (linear in position,
    spherical in rotation) where they are at most ``MAX_GAP_S`` apart, or taken at its nearest
    stamp within ``POSE_TOLERANCE_S`` just outside its range; else no pose."""

    parent: dict[str, str] = field(default_factory=dict)
    static: dict[str, np.ndarray] = field(default_factory=dict)
    moving: dict[str, tuple[list[float], list[np.ndarray]]] = field(default_factory=dict)

    def add(self, parent: str, child: str, t: float, T: np.ndarray, static: bool = False) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        self.parent[child] = parent
        if static:
            self.static[child] = T
        else:
            times, poses = self.moving.setdefault(child, ([], []))
            times.append(t)
            poses.append(T)

    def chain(self, frame: str) -> Iterator[str]:
        seen, frame = set(), frame.lstrip("/")
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            yield frame
            frame = self.parent[frame]

    def root(self, frame: str) -> str:
        frame = frame.lstrip("/")
        for child in self.chain(frame):
            frame = self.parent[child]
        return frame

    def poses(self, frame: str, times: np.ndarray) -> list[np.ndarray | None]:
        """``T_root_frame`` at each of ``times`` (s), None where a link has no pose then."""
        out: list[np.ndarray | None] = [np.eye(4) for _ in times]
        links = list(self.chain(frame))
        if not links:
            return [None] * len(times)
        for child in links:
            edges = [self.static[child]] * len(times) if child in self.static else (
                self._link_at(child, times))  # fmt: skip
            out = [None if T is None or e is None else e @ T for T, e in zip(out, edges)]
        return out

    def _link_at(self, child: str, query: np.ndarray) -> list[np.ndarray | None]:
        times, poses = self.moving.get(child, ([], []))
        if not times:
            return [None] * len(query)
        order = np.argsort(times, kind="stable")
        t = np.asarray(times)[order]
        keep = np.append(np.diff(t) > 0, True)  # one sample per stamp: the last one sent
        t, T = t[keep], np.stack([poses[i] for i in order])[keep]
        inside = interpolate_poses(t, T, query)
        after = np.clip(np.searchsorted(t, query), 1, len(t) - 1) if len(t) > 1 else None
        out = []
        for k, q in enumerate(query):
            if inside[k] is not None:
                gap = t[after[k]] - t[after[k] - 1] if after is not None else 0.0
                out.append(inside[k] if gap <= MAX_GAP_S else None)
                continue
            near = int(np.argmin(np.abs(t - q)))
            out.append(T[near] if abs(t[near] - q) <= POSE_TOLERANCE_S else None)
        return out
