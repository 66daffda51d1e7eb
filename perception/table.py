"""The proposals of a sequence as one table, and the files it and its companions live in.

``proposals.csv`` has one row per proposal, its row number being the proposal id every other
file refers to: ``frame, name, x0, y0, x1, y1, score, gt_instance`` (box in pixel-edge
coordinates of the frame as read; ``gt_instance`` is the annotated instance it overlaps at
IoU >= 0.5, 0 for background, -1 for a box matching only boxes under the size filter, -2 where
the sequence has no annotations). ``pairs.csv`` holds the associated pairs
(``a, b, frame_a, frame_b, iou``), ``frame_pairs.csv`` the candidate frame pairs
(``frame_a, frame_b``), ``embeddings.npy`` one float32 row per proposal.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping import imageio
from mapping.errors import InputError
from perception.association import Pairs

PROPOSALS = "proposals.csv"
PAIRS = "pairs.csv"
FRAME_PAIRS = "frame_pairs.csv"
EMBEDDINGS = "embeddings.npy"
NO_ANNOTATIONS = -2
IGNORED = -1
BACKGROUND = 0
_COLUMNS = ("frame", "name", "x0", "y0", "x1", "y1", "score", "gt_instance")
_PAIR_COLUMNS = ("a", "b", "frame_a", "frame_b", "iou")


@dataclass(frozen=True, eq=False)
class ProposalTable:
    """All proposals of a sequence: ``frame`` (N,) int64, ``name`` (N,) frame names,
    ``boxes_xyxy_px`` (N,4) float32, ``score`` (N,) float32, ``gt_instance`` (N,) int64;
    rows sorted by frame. ``frames`` is the sequence's frame count."""

    frame: np.ndarray
    name: np.ndarray
    boxes_xyxy_px: np.ndarray
    score: np.ndarray
    gt_instance: np.ndarray
    frames: int

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def first_id(self) -> np.ndarray:
        """(frames,) the proposal id of each frame's first proposal."""
        return np.searchsorted(self.frame, np.arange(self.frames))

    def boxes_of(self, frame: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.frame, [frame, frame + 1])
        return self.boxes_xyxy_px[lo:hi]

    def ids_of(self, frame: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.frame, [frame, frame + 1])
        return np.arange(lo, hi)

    def write(self, path: Path) -> None:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(_COLUMNS)
        for f, n, box, s, g in zip(
            self.frame, self.name, self.boxes_xyxy_px, self.score, self.gt_instance
        ):
            writer.writerow([int(f), n, *(f"{c:.1f}" for c in box), f"{s:.4f}", int(g)])
        imageio.atomic_write_text(path, buffer.getvalue())

    @staticmethod
    def read(path: Path, frames: int) -> ProposalTable:
        rows = _read_csv(path, _COLUMNS)
        try:
            table = ProposalTable(
                frame=np.array([int(r[0]) for r in rows], np.int64),
                name=np.array([r[1] for r in rows], dtype=object),
                boxes_xyxy_px=np.array([[float(c) for c in r[2:6]] for r in rows], np.float32),
                score=np.array([float(r[6]) for r in rows], np.float32),
                gt_instance=np.array([int(r[7]) for r in rows], np.int64),
                frames=frames,
            )
        except (ValueError, IndexError):
            raise InputError(
                path, "a row is not frame,name,x0,y0,x1,y1,score,gt_instance"
            ) from None
        table.boxes_xyxy_px.shape = (-1, 4)
        if len(table) and (np.any(np.diff(table.frame) < 0) or table.frame.max() >= frames):
            raise InputError(path, f"frames must be sorted and below {frames}")
        return table


def write_pairs(path: Path, pairs: Pairs) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(_PAIR_COLUMNS)
    for row in zip(pairs.a, pairs.b, pairs.frame_a, pairs.frame_b, pairs.iou):
        writer.writerow([int(row[0]), int(row[1]), int(row[2]), int(row[3]), f"{row[4]:.4f}"])
    imageio.atomic_write_text(path, buffer.getvalue())


def read_pairs(path: Path, proposals: int) -> Pairs:
    rows = _read_csv(path, _PAIR_COLUMNS)
    try:
        columns = np.array([[float(c) for c in r] for r in rows], np.float64).reshape(-1, 5)
    except ValueError:
        raise InputError(path, "a row is not a,b,frame_a,frame_b,iou") from None
    ints = columns[:, :4].astype(np.int64)
    if len(ints) and (ints[:, :2].min() < 0 or ints[:, :2].max() >= proposals):
        raise InputError(path, f"proposal ids must lie in 0..{proposals - 1}")
    return Pairs(ints[:, 0], ints[:, 1], ints[:, 2], ints[:, 3], columns[:, 4].astype(np.float32))


def write_frame_pairs(path: Path, frame_pairs: np.ndarray) -> None:
    lines = ["frame_a,frame_b"] + [f"{int(a)},{int(b)}" for a, b in frame_pairs]
    imageio.atomic_write_text(path, "\n".join(lines) + "\n")


def read_frame_pairs(path: Path) -> np.ndarray:
    rows = _read_csv(path, ("frame_a", "frame_b"))
    try:
        return np.array([[int(a), int(b)] for a, b in rows], np.int64).reshape(-1, 2)
    except ValueError:
        raise InputError(path, "a row is not frame_a,frame_b") from None


def _read_csv(path: Path, columns: tuple[str, ...]) -> list[list[str]]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "missing: run the stage that writes it first")
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    if not rows or tuple(rows[0]) != columns:
        raise InputError(path, f"header must be {','.join(columns)}")
    bad = next((n for n, r in enumerate(rows[1:], 2) if len(r) != len(columns)), None)
    if bad is not None:
        raise InputError(path, f"expected {len(columns)} columns", bad)
    return rows[1:]
