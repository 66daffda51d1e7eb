"""``ssod rerun RUN --out run.rrd``: a run as a Rerun recording, for interactive viewing.

Optional (``pip install ssod[rerun]``). The recording holds, on the ``frame`` timeline, each
frame's camera (pose and pinhole), its colour image (JPEG-encoded, so the file stays small) and
its proposals as 2D boxes (each labelled with its cluster where the run has clusters); static,
the camera trajectory, the fused map's points and the object map's boxes with their labels.
World axes are the map frame's (which way is up depends on the pose source: estimated maps
start at the first camera); camera axes OpenCV's (x right, y down, z forward). Frames
without a pose are left out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapping.errors import InputError
from tools.config import SsodConfig
from tools.report import run_objects
from tools.runs import map_points

MAP_POINTS = 200_000


def write_rrd(run: Path, out: Path, config: SsodConfig, every: int = 1, progress=None) -> Path:
    """The run folder ``run`` as the Rerun recording ``out``; every ``every``-th frame."""
    try:
        import rerun as rr
    except ImportError:
        raise InputError(
            run, "the Rerun export needs the rerun-sdk package: pip install 'ssod[rerun]'"
        ) from None
    from perception.table import PROPOSALS, ProposalTable
    from tools.perception_stage import run_poses
    from tools.runs import run_sequence

    run, out = Path(run), Path(out)
    seq = run_sequence(run, config)
    _, poses = run_poses(run, seq, "run")
    table = ProposalTable.read(run / PROPOSALS, len(seq)) if (run / PROPOSALS).is_file() else None
    cluster = _cluster_of(run, table)
    partial = out.with_name(f".{out.name}.partial")
    rec = rr.RecordingStream("ssod", recording_id=run.resolve().name)
    rec.save(partial)
    try:
        _log_static(rec, rr, run, poses)
        # A frame without a pose would show at the last posed frame's place: left out.
        frames = [i for i in range(0, len(seq), max(1, every)) if poses[i] is not None]
        for n, frame in enumerate(seq.frames(frames)):
            i = frame.index
            rec.set_time("frame", sequence=i)
            _log_frame(rec, rr, frame, poses[i], table, cluster)
            if progress:
                progress("rerun", n + 1, len(frames))
        rec.flush()
        rec.disconnect()
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    partial.replace(out)
    return out


def _cluster_of(run: Path, table) -> np.ndarray | None:
    from tools.discovery_stage import CLUSTERS, read_cluster_labels

    if table is None or not (run / CLUSTERS).is_file():
        return None
    return read_cluster_labels(run / CLUSTERS, len(table))


def _log_static(rec, rr, run: Path, poses) -> None:
    centres = np.array([p[:3, 3] for p in poses if p is not None])
    if len(centres) > 1:
        rec.log("world/trajectory", rr.LineStrips3D([centres]), static=True)
    sample = map_points(run, MAP_POINTS)
    if sample is not None:
        points, colours = sample
        rec.log("world/map", rr.Points3D(points, colors=colours if len(colours) else None,
                                         radii=0.005), static=True)  # fmt: skip
    objects = run_objects(run)
    if objects:
        lo = np.array([o["aabb_min_m"] for o in objects])
        hi = np.array([o["aabb_max_m"] for o in objects])
        labels = [o["label"] or f"object {o['id']}" for o in objects]
        rec.log("world/objects", rr.Boxes3D(mins=lo, sizes=hi - lo, labels=labels),
                static=True)  # fmt: skip


def _log_frame(rec, rr, frame, T_world_cam, table, cluster) -> None:
    import cv2

    i = frame.index
    k = frame.intrinsics
    camera = "world/camera"
    rec.log(camera, rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))
    rec.log(camera, rr.Pinhole(image_from_camera=k.K, resolution=[k.width, k.height],
                               camera_xyz=rr.ViewCoordinates.RDF))  # fmt: skip
    ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(frame.rgb[:, :, ::-1]))
    if ok:
        rec.log(f"{camera}/image", rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
    if table is not None:
        ids = table.ids_of(i)
        labels = None if cluster is None else [
            "-" if cluster[j] < 0 else f"cluster {cluster[j]}" for j in ids
        ]  # fmt: skip
        boxes = rr.Boxes2D(
            array=table.boxes_xyxy_px[ids], array_format=rr.Box2DFormat.XYXY, labels=labels
        )
        rec.log(f"{camera}/image/proposals", boxes)
