"""One sequence type for every dataset: readers parse their metadata into it, it streams frames.

A reader (TUM, AVD, ...) only parses file lists, poses and annotations into ``FrameRecord``s;
``Sequence`` loads the images lazily, one frame at a time (a pass over them reads a couple ahead
in a thread), checks them and rectifies them, so a long recording never sits in memory and every
dataset behaves alike downstream.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping import imageio
from mapping.camera import CameraModel, Rectifier
from mapping.errors import InputError
from mapping.frame import BoxAnnotation, Frame, Instance, Intrinsics, Neighbor
from mapping.geometry import min_box_size_px


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame lies on disk and what is known of it, before any image is read.

    ``depth_scale_m`` converts the depth image's integer units to metres (1/5000 for TUM,
    1/1000 for AVD). ``boxes`` are in raw (unrectified, full-size) pixel-edge coordinates.
    """

    name: str
    timestamp: float
    rgb_path: Path
    depth_path: Path
    depth_scale_m: float
    T_world_cam: np.ndarray | None = None
    boxes: tuple[BoxAnnotation, ...] = ()


@dataclass
class Sequence:
    """A readable RGB-D sequence: its frames (streamed), camera, poses, view graph and annotations.

    Build one with ``mapping.readers.open_sequence``. ``adjacency[i]`` lists the views reached
    from frame ``i`` (frame order for a video, AVD's move pointers for a grid scan).
    """

    path: Path
    format: str
    records: list[FrameRecord]
    camera: CameraModel
    adjacency: Mapping[int, tuple[Neighbor, ...]]
    instances: Mapping[int, Instance] = field(default_factory=dict)
    has_annotations: bool = False
    resize_width: int | None = None
    undistort: bool = True

    def __post_init__(self) -> None:
        self.rectifier = Rectifier(self.camera, self.resize_width, self.undistort)
        self._boxes = [self._rectified_boxes(r.boxes) for r in self.records]

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def frames(self, indices: Iterable[int] | None = None, ahead: int = 2) -> Iterator[Frame]:
        """The frames at ``indices`` (every frame by default) in their order; while the caller
        works on one, up to ``ahead`` of the next are read (0: none).

        Decoding a frame's PNGs is as much work as a mapping step on it, and OpenCV lets go of
        the interpreter while it decodes: one reader thread keeps a second core on it while the
        caller works. The frames and any error, reading one or drawing the next index, arrive
        where the old one-by-one loop met them; frames read ahead of a consumer that stops are
        dropped.
        """
        if ahead < 0:
            raise ValueError(f"ahead must be 0 or more, got {ahead}")
        order = iter(range(len(self)) if indices is None else indices)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="ssod-reader") as reader:
            pending: deque[Future] = deque()

            def request() -> None:
                try:
                    index = next(order)
                except StopIteration:
                    return
                except Exception as error:  # raised where its frame would have been
                    failed: Future = Future()
                    failed.set_exception(error)
                    pending.append(failed)
                    return
                pending.append(reader.submit(self.frame, index))

            try:
                for _ in range(ahead + 1):
                    request()
                while pending:
                    frame = pending.popleft().result()
                    yield frame
                    request()
            finally:
                for future in pending:
                    future.cancel()

    @property
    def intrinsics(self) -> Intrinsics:
        """The pinhole camera of the frames as read (after undistortion and resizing)."""
        return self.rectifier.intrinsics

    @property
    def has_poses(self) -> bool:
        return any(r.T_world_cam is not None for r in self.records)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.records]

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([r.timestamp for r in self.records], dtype=np.float64)

    def pose(self, index: int) -> np.ndarray | None:
        """Frame ``index``'s ``T_world_cam`` without reading its images."""
        return self.records[index].T_world_cam

    def boxes(self, index: int) -> tuple[BoxAnnotation, ...]:
        """Frame ``index``'s ground-truth boxes in rectified coordinates, without its images."""
        return self._boxes[index]

    def frame(self, index: int) -> Frame:
        """Frame ``index``, read from disk now."""
        r = self.records[index]
        rgb = imageio.read_rgb(r.rgb_path)
        depth_raw = imageio.read_depth_u16(r.depth_path)
        raw_w, raw_h = self.rectifier.raw_size
        if rgb.shape[:2] != depth_raw.shape:
            raise InputError(
                r.depth_path,
                f"depth is {depth_raw.shape[1]}x{depth_raw.shape[0]} but its rgb "
                f"{r.rgb_path.name} is {rgb.shape[1]}x{rgb.shape[0]}",
            )
        if rgb.shape[:2] != (raw_h, raw_w):
            raise InputError(
                r.rgb_path,
                f"image is {rgb.shape[1]}x{rgb.shape[0]} but the camera is {raw_w}x{raw_h}",
            )
        depth_m = depth_raw.astype(np.float32) * np.float32(r.depth_scale_m)
        return Frame(
            index=index,
            timestamp=r.timestamp,
            name=r.name,
            rgb=self.rectifier.rgb(rgb),
            depth_m=self.rectifier.depth(depth_m),
            intrinsics=self.intrinsics,
            T_world_cam=r.T_world_cam,
            boxes=self._boxes[index],
        )

    def _rectified_boxes(self, boxes: tuple[BoxAnnotation, ...]) -> tuple[BoxAnnotation, ...]:
        k = self.intrinsics
        min_w, min_h = min_box_size_px(k.width, k.height)
        out = []
        for b in boxes:
            box = self.rectifier.box(b.box_xyxy_px)
            if box is None:
                continue
            small = (box[2] - box[0]) < min_w or (box[3] - box[1]) < min_h
            out.append(
                BoxAnnotation(
                    box_xyxy_px=box,
                    instance_id=b.instance_id,
                    category=b.category,
                    difficulty=b.difficulty,
                    visibility=b.visibility,
                    ignored=b.ignored or small,
                )
            )
        return tuple(out)


def video_adjacency(n: int) -> dict[int, tuple[Neighbor, ...]]:
    """The view graph of a video: each frame links to the one before and after it."""
    graph = {}
    for i in range(n):
        links = []
        if i + 1 < n:
            links.append(Neighbor(i + 1, "next"))
        if i > 0:
            links.append(Neighbor(i - 1, "previous"))
        graph[i] = tuple(links)
    return graph
