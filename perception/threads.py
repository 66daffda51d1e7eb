"""How many threads torch computes with, and how many cores ssod may use.

A training run's weights depend on torch's thread count (its reductions split the work by
thread), and torch's own default reads ``OMP_NUM_THREADS``, which Ray sets to a task's CPUs: the
same config would give other bytes under ``ssod batch`` than under ``ssod run``. The count is
therefore set from the config alone, and from the cores this process may use where the config
leaves it to ssod.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

CGROUP_ROOT = Path("/sys/fs/cgroup")


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity, capped by the CPU quota of its
    control group (a container started with ``--cpus 2`` lists every host core in its affinity
    but gets two cores' time), not the machine's count."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    return max(1, min(cores, quota)) if quota else cores


def cgroup_cpu_quota(root: Path = CGROUP_ROOT, own: str | None = None) -> int | None:
    """The cores a control group's CPU quota amounts to (rounded up), or None where no quota
    is set or none can be read: cgroup v2's ``cpu.max`` of this process's group (``own``, its
    path in ``/proc/self/cgroup``) or of the root seen from here, else cgroup v1's
    ``cpu.cfs_quota_us`` over ``cpu.cfs_period_us``."""
    own = _own_cgroup() if own is None else own
    for folder in dict.fromkeys((root / own.lstrip("/"), root)):
        try:
            limit, period = (folder / "cpu.max").read_text().split()[:2]
        except (OSError, ValueError):
            continue
        return None if limit == "max" else _cores(limit, period)
    try:
        limit = (root / "cpu" / "cpu.cfs_quota_us").read_text()
        period = (root / "cpu" / "cpu.cfs_period_us").read_text()
    except OSError:
        return None
    return _cores(limit, period)


def _cores(limit: str, period: str) -> int | None:
    try:
        limit_us, period_us = int(limit), int(period)
    except ValueError:
        return None
    return math.ceil(limit_us / period_us) if limit_us > 0 and period_us > 0 else None


def _own_cgroup() -> str:
    """This process's cgroup v2 path ("" where it has none or it cannot be read)."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return ""
    return next((line[3:] for line in lines if line.startswith("0::")), "")


def torch_threads(threads: int) -> int:
    """The threads torch computes with under the config's ``threads`` (0: every core)."""
    return threads or available_cores()


def use_torch_threads(threads: int) -> None:
    """Sets torch's intra-op threads as ``torch_threads`` has them."""
    import torch

    count = torch_threads(threads)
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
