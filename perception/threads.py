"""How many threads torch computes with, and how many cores ssod may use.

A training run's weights depend on torch's thread count (its reductions split the work by
thread), and torch's own default reads ``OMP_NUM_THREADS``, which Ray sets to a task's CPUs: the
same config would give other bytes under ``ssod batch`` than under ``ssod run``. The count is
therefore set from the config alone, and from the cores this process may use where the config
leaves it to ssod.
"""

from __future__ import annotations


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity, capped by its control group's CPU
    quota (a container started with ``--cpus 2`` lists every host core in its affinity but
    gets two cores' time), not the machine's count. joblib's (loky's) count, which reads both
    (cgroup v2 ``cpu.max`` or v1's CFS quota) and ``LOKY_MAX_CPU_COUNT``."""
    import joblib

    return max(1, joblib.cpu_count())


def torch_threads(threads: int) -> int:
    """The threads torch computes with under the config's ``threads`` (0: every core)."""
    return threads or available_cores()


def use_torch_threads(threads: int) -> None:
    """Sets torch's intra-op threads as ``torch_threads`` has them."""
    import torch

    count = torch_threads(threads)
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
