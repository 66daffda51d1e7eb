"""How many threads Open3D may use, for a stretch of code.

Open3D's ICP, RGB-D odometry and RANSAC registration sum their per-thread partial results in
the order the threads finish: with more than one thread the same inputs give poses that differ
in their last bits from run to run, and a pose graph or an acceptance test can amplify that.
One thread makes them bit-identical.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import open3d as o3d


@contextmanager
def open3d_threads(threads: int) -> Iterator[None]:
    """Open3D limited to ``threads`` threads inside the block (0: leave it as it is)."""
    if threads <= 0:
        yield
        return
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(threads)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)
