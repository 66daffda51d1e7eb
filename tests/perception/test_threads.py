"""The cores ssod may use: its affinity, capped by a control group's CPU quota (joblib's count)."""

from __future__ import annotations

import os

import joblib
import pytest

from perception.threads import available_cores, torch_threads


def test_the_count_is_joblibs_which_reads_the_cgroup_quota():
    assert available_cores() == joblib.cpu_count() >= 1


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")
def test_the_count_follows_the_affinity():
    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(before)})
        assert available_cores() == 1 and torch_threads(0) == 1 and torch_threads(3) == 3
    finally:
        os.sched_setaffinity(0, before)
    assert available_cores() <= len(before)


def test_a_cap_below_the_affinity_caps_the_count(monkeypatch):
    monkeypatch.setenv("LOKY_MAX_CPU_COUNT", "1")  # capped as a quota caps it, by the minimum
    assert available_cores() == 1
