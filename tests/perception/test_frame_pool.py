import dataclasses
import multiprocessing
import os
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pytest

from mapping.readers import open_sequence
from perception import frame_pool
from perception.frame_pool import pool_workers, proposed_frames, share_cores
from perception.geometric import GeometricProposals


def test_worker_processes_propose_what_one_process_does(perception_world, monkeypatch):
    seq = open_sequence(perception_world / "grid_1")
    seq = dataclasses.replace(seq, records=seq.records[:5])
    monkeypatch.setattr(frame_pool, "POOL_LEAST_FRAMES", 2)  # a pool even for five frames
    source = GeometricProposals(width=160)
    alone = list(proposed_frames(seq, source, workers=1))
    pooled = list(proposed_frames(seq, source, workers=2))
    assert len(pooled) == len(seq) and sum(len(p) for p in alone) > 0
    for one, many in zip(alone, pooled, strict=True):
        assert np.array_equal(one.boxes_xyxy_px, many.boxes_xyxy_px)
        assert np.array_equal(one.scores, many.scores)


def test_a_process_beside_others_proposes_with_its_share_of_the_cores(monkeypatch):
    monkeypatch.setattr(frame_pool, "available_cores", lambda: 8)
    monkeypatch.setattr(frame_pool, "_cores_shared", None)
    assert pool_workers(0) == 8 and pool_workers(3) == 3 and pool_workers(12) == 12
    share_cores(1)
    assert pool_workers(0) == 1 and pool_workers(3) == 1  # a named count is capped too
    share_cores(16)
    assert pool_workers(0) == 8 and pool_workers(12) == 12


def test_a_daemonic_process_proposes_alone(perception_world, monkeypatch):
    # A daemonic process may not start children: it proposes in itself instead of failing.
    seq = open_sequence(perception_world / "grid_1")
    seq = dataclasses.replace(seq, records=seq.records[:3])
    monkeypatch.setattr(frame_pool, "POOL_LEAST_FRAMES", 2)
    monkeypatch.setattr(multiprocessing.current_process(), "daemon", True, raising=False)
    assert len(list(proposed_frames(seq, GeometricProposals(width=160), workers=2))) == 3


class _DiesOnThirdFrame(GeometricProposals):
    def propose(self, frame):
        if frame.name == self.fatal:
            os._exit(3)  # a worker killed mid-frame (out of memory, a signal)
        return super().propose(frame)


def test_a_worker_that_dies_raises_in_the_parent(perception_world, monkeypatch):
    seq = open_sequence(perception_world / "grid_1")
    seq = dataclasses.replace(seq, records=seq.records[:6])
    monkeypatch.setattr(frame_pool, "POOL_LEAST_FRAMES", 2)
    source = _DiesOnThirdFrame(width=160)
    source.fatal = seq.records[2].name
    with pytest.raises(BrokenProcessPool):
        list(proposed_frames(seq, source, workers=2))
    # The fork server outlives a broken pool: the next one proposes as one process does.
    healthy = GeometricProposals(width=160)
    pooled = list(proposed_frames(seq, healthy, workers=2))
    assert [len(p) for p in pooled] == [len(healthy.propose(seq.frame(i))) for i in range(6)]
