"""What a sequence holds, measured from the files (``ssod info``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.readers import open_sequence
from mapping.sequence import Sequence
from tools.config import ReaderConfig


def open_configured(
    path: str | Path, reader: ReaderConfig, intrinsics_override: dict | None = None
) -> Sequence:
    """The sequence at ``path`` read with the config's reader options (plus TUM flag overrides)."""
    options = {"resize_width": reader.resize_width, "undistort": reader.undistort}
    if reader.format != "avd":
        options.update(
            association_tolerance_s=reader.association_tolerance_s,
            depth_factor=reader.depth_factor,
            intrinsics_path=reader.intrinsics_file,
            intrinsics_override=intrinsics_override or None,
        )
    return open_sequence(path, reader.format, **options)


@dataclass(frozen=True)
class SequenceInfo:
    format: str
    frames: int
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_model: str
    duration_s: float
    depth_min_m: float
    depth_max_m: float
    depth_valid_share: float
    posed_frames: int
    view_links: int
    annotated: bool
    boxes: int
    boxes_ignored: int
    instances: int
    instances_seen: int
    categories: dict[str, int]


def sequence_info(seq: Sequence, depth_samples: int = 8) -> SequenceInfo:
    """Facts about ``seq``; depth statistics come from ``depth_samples`` evenly spaced frames."""
    k = seq.intrinsics
    picks = np.unique(np.linspace(0, len(seq) - 1, min(depth_samples, len(seq))).astype(int))
    lo, hi, valid = np.inf, 0.0, []
    for i in picks:
        d = seq.frame(int(i)).depth_m
        ok = d > 0
        valid.append(ok.mean())
        if ok.any():
            lo, hi = min(lo, float(d[ok].min())), max(hi, float(d[ok].max()))
    boxes = [b for i in range(len(seq)) for b in seq.boxes(i)]
    seen = {b.instance_id for b in boxes}
    categories = Counter(inst.category for inst in seq.instances.values())
    times = seq.timestamps
    return SequenceInfo(
        format=seq.format,
        frames=len(seq),
        width=k.width,
        height=k.height,
        fx=k.fx,
        fy=k.fy,
        cx=k.cx,
        cy=k.cy,
        camera_model=seq.camera.model,
        duration_s=float(times[-1] - times[0]) if len(times) else 0.0,
        depth_min_m=lo if np.isfinite(lo) else 0.0,
        depth_max_m=hi,
        depth_valid_share=float(np.mean(valid)) if valid else 0.0,
        posed_frames=sum(seq.pose(i) is not None for i in range(len(seq))),
        view_links=sum(len(v) for v in seq.adjacency.values()),
        annotated=seq.has_annotations,
        boxes=len(boxes),
        boxes_ignored=sum(b.ignored for b in boxes),
        instances=len(seq.instances),
        instances_seen=len(seen),
        categories=dict(sorted(categories.items())),
    )
