"""A sequence's frames proposed in several processes at once.

A geometric frame's proposals depend on that frame alone (its RANSAC draws from a generator
seeded for the frame), so worker processes give the table one process
gives, byte for byte, in frame order. Workers are forked from multiprocessing's fork server,
not from the parent (which may hold OpenMP and torch thread pools a forked child could deadlock
on) and not spawned: a spawned worker imports the caller's main module and ssod anew (2-3 s a
worker with ``ssod`` as the main module, ~10 s beside a script that imports torch), where the
server imports them once and forks each worker ready in milliseconds.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

from mapping.sequence import Sequence
from perception.proposals import Proposals, ProposalSource
from perception.threads import available_cores

# Below this many frames a pool's start (the fork server's imports, once a process, and the
# sequence pickled to each worker) eats most of what it saves.
POOL_LEAST_FRAMES = 100
# What the fork server imports before it forks a worker: the caller's main module (which a
# worker would otherwise run again), this module (the workers' functions; it imports the
# sequence readers) and the geometric source.
SERVER_PRELOAD = ["__main__", "perception.frame_pool", "perception.geometric"]
# Frames a worker takes at a time: few enough that the last ones spread over every worker.
CHUNK_FRAMES = 2

_seq: Sequence | None = None
_source: ProposalSource | None = None
_cores_shared: int | None = None


def share_cores(count: int | None) -> None:
    """This process runs beside other work on ``count`` of the machine's cores (None: it has
    them all): ``pool_workers`` gives no more."""
    global _cores_shared
    _cores_shared = count


def shared_cores() -> int | None:
    """The count ``share_cores`` last set (None: every core)."""
    return _cores_shared


def pool_workers(configured: int) -> int:
    """The workers a stage may run at once (the proposal processes, the mapping stage's
    registration threads): ``configured`` (0: every core this process may run on), never more
    than the cores it shares (``share_cores``)."""
    wanted = configured or available_cores()
    return max(1, min(wanted, _cores_shared or wanted))


def proposed_frames(seq: Sequence, source: ProposalSource, workers: int) -> Iterator[Proposals]:
    """The proposals of every frame in order, made by ``workers`` processes where the source
    allows it (``source.per_frame``), the sequence is long enough and this process may have
    children (a daemonic one may not), else in this process. A worker that dies raises
    ``BrokenProcessPool`` here rather than leaving its frames unanswered."""
    alone = workers <= 1 or len(seq) < POOL_LEAST_FRAMES or not source.per_frame
    if alone or multiprocessing.current_process().daemon:
        for frame in seq:
            yield source.propose(frame)
        return
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(SERVER_PRELOAD)  # no effect once the server runs
    pool = ProcessPoolExecutor(workers, context, initializer=_adopt, initargs=(seq, source))
    try:
        yield from pool.map(_worker_proposals, range(len(seq)), chunksize=CHUNK_FRAMES)
    finally:  # also when the caller stops early: frames not yet begun are dropped
        pool.shutdown(wait=True, cancel_futures=True)


def _adopt(seq: Sequence, source: ProposalSource) -> None:
    import signal

    import cv2

    global _seq, _source
    _seq, _source = seq, source
    cv2.setNumThreads(1)  # one core per worker: the workers are the parallelism
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle


def _worker_proposals(i: int) -> Proposals:
    return _source.propose(_seq.frame(i))
