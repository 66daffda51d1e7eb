"""The cores ssod may use: affinity, capped by a control group's CPU quota."""

from __future__ import annotations

import pytest

from perception import threads
from perception.threads import cgroup_cpu_quota


@pytest.mark.parametrize(
    ("cpu_max", "cores"),
    [("200000 100000\n", 2), ("150000 100000\n", 2), ("max 100000\n", None), ("junk\n", None)],
)
def test_a_cgroup_v2_quota_is_read_from_the_process_group(tmp_path, cpu_max, cores):
    group = tmp_path / "docker" / "abc"
    group.mkdir(parents=True)
    (group / "cpu.max").write_text(cpu_max)
    (tmp_path / "cpu.max").write_text("max 100000\n")  # the root's, not ours
    assert cgroup_cpu_quota(tmp_path, "/docker/abc") == cores


def test_the_root_group_stands_in_where_the_own_one_has_no_file(tmp_path):
    (tmp_path / "cpu.max").write_text("300000 100000\n")
    assert cgroup_cpu_quota(tmp_path, "/elsewhere") == 3


@pytest.mark.parametrize(("quota", "cores"), [("400000\n", 4), ("-1\n", None)])
def test_a_cgroup_v1_quota(tmp_path, quota, cores):
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text(quota)
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert cgroup_cpu_quota(tmp_path, "") == cores


def test_no_cgroup_files_mean_no_quota(tmp_path):
    assert cgroup_cpu_quota(tmp_path, "") is None


def test_the_quota_caps_the_affinity(monkeypatch):
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: 2)
    assert threads.available_cores() == 2
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: None)
    assert threads.available_cores() == 16
    monkeypatch.setattr(threads, "cgroup_cpu_quota", lambda: 64)
    assert threads.available_cores() == 16
