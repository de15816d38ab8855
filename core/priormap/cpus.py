"""The CPUs a process really has, and the thread count a compute-heavy process takes by default.

`os.cpu_count()` reports the machine; a process may be pinned to fewer CPUs (its affinity mask) or
limited by its container's CPU quota (cgroup v2 `cpu.max`, v1 `cpu.cfs_quota_us`). Under the quota a
pool sized to the machine's CPUs is throttled, and on a small machine a second intra-op thread competes
with the process's own I/O, decode and gRPC threads: on 2 cores, one torch thread served 3.00 frames/s
against 2.58 with two. So a process that is told 0 threads takes half the CPUs it has, at least one.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from priormap.errors import InvalidArgument

CGROUP_ROOT = Path("/sys/fs/cgroup")


def available_cpus(cgroup_root: Path = CGROUP_ROOT) -> int:
    """The CPUs this process may run on: its affinity mask, bounded by its cgroup's CPU quota."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = cgroup_cpu_quota(cgroup_root)
    return max(1, min(cpus, math.ceil(quota)) if quota else cpus)


def cgroup_cpu_quota(cgroup_root: Path = CGROUP_ROOT) -> float | None:
    """CPUs' worth of time the cgroup allows per period, or None without a limit."""
    v2 = cgroup_root / "cpu.max"
    if v2.is_file():
        fields = v2.read_text().split()
        if len(fields) == 2 and fields[0] != "max":
            return _ratio(fields[0], fields[1])
        return None
    quota, period = cgroup_root / "cpu" / "cpu.cfs_quota_us", cgroup_root / "cpu" / "cpu.cfs_period_us"
    if quota.is_file() and period.is_file():
        return _ratio(quota.read_text().strip(), period.read_text().strip())
    return None


def _ratio(quota: str, period: str) -> float | None:
    """The quota in CPUs (quota over period), or None for no limit or unreadable values."""
    try:
        q, p = int(quota), int(period)
    except ValueError:
        return None
    return q / p if q > 0 and p > 0 else None


def compute_threads(requested: int, cgroup_root: Path = CGROUP_ROOT) -> int:
    """`requested` when positive; for 0, half the CPUs this process has, at least one.

    Raises:
        InvalidArgument: a negative request.
    """
    if requested < 0:
        raise InvalidArgument("threads", f"must be >= 0, got {requested}")
    return requested or max(1, available_cpus(cgroup_root) // 2)
