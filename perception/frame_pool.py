"""A sequence's frames proposed in several processes at once.

A geometric frame's proposals depend on that frame alone (its RANSAC is seeded per frame, and
each process has its own Open3D generator), so worker processes give the table one process
gives, byte for byte, in frame order. Workers are spawned, not forked: the parent may hold
OpenMP and torch thread pools a forked child could deadlock on.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator

from mapping.sequence import Sequence
from perception.proposals import Proposals, ProposalSource
from perception.threads import available_cores

# Below this many frames a pool's start (each worker imports ssod, OpenCV and Open3D: 2-3 s on
# two cores) eats most of what it saves at 60 ms a frame.
POOL_LEAST_FRAMES = 100
# Frames a worker takes at a time: few enough that the last ones spread over every worker.
CHUNK_FRAMES = 2

_seq: Sequence | None = None
_source: ProposalSource | None = None
_cores_shared: int | None = None


def share_cores(count: int | None) -> None:
    """This process runs beside other work on ``count`` of the machine's cores (None: it has
    them all): ``pool_workers(0)`` gives no more."""
    global _cores_shared
    _cores_shared = count


def pool_workers(configured: int) -> int:
    """The processes to propose with: ``configured``, or where that is 0 every core this
    process may run on, less where it shares them (``share_cores``)."""
    if configured:
        return configured
    return max(1, min(available_cores(), _cores_shared or available_cores()))


def proposed_frames(seq: Sequence, source: ProposalSource, workers: int) -> Iterator[Proposals]:
    """The proposals of every frame in order, made by ``workers`` processes where the source
    allows it (``source.per_frame``) and the sequence is long enough, else in this process."""
    if workers <= 1 or len(seq) < POOL_LEAST_FRAMES or not source.per_frame:
        for i in range(len(seq)):
            yield source.propose(seq.frame(i))
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, initializer=_adopt, initargs=(seq, source)) as pool:
        yield from pool.imap(_worker_proposals, range(len(seq)), CHUNK_FRAMES)


def _adopt(seq: Sequence, source: ProposalSource) -> None:
    import cv2

    global _seq, _source
    _seq, _source = seq, source
    cv2.setNumThreads(1)  # one core per worker: the workers are the parallelism


def _worker_proposals(i: int) -> Proposals:
    return _source.propose(_seq.frame(i))
