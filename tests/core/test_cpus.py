"""CPUs a process has: affinity, cgroup v1 and v2 quotas, and the default thread count."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from priormap.cpus import available_cpus, cgroup_cpu_quota, compute_threads
from priormap.errors import InvalidArgument

AFFINITY = len(os.sched_getaffinity(0))


def _v2(root: Path, text: str) -> Path:
    root.mkdir(exist_ok=True)
    (root / "cpu.max").write_text(text)
    return root


def _v1(root: Path, quota: str, period: str) -> Path:
    (root / "cpu").mkdir(parents=True)
    (root / "cpu" / "cpu.cfs_quota_us").write_text(quota)
    (root / "cpu" / "cpu.cfs_period_us").write_text(period)
    return root


def test_quotas_of_both_cgroup_versions(tmp_path: Path) -> None:
    assert cgroup_cpu_quota(_v2(tmp_path / "a", "150000 100000\n")) == 1.5
    assert cgroup_cpu_quota(_v2(tmp_path / "b", "max 100000\n")) is None
    assert cgroup_cpu_quota(_v1(tmp_path / "c", "50000", "100000")) == 0.5
    assert cgroup_cpu_quota(_v1(tmp_path / "d", "-1", "100000")) is None
    assert cgroup_cpu_quota(tmp_path / "none") is None


def test_the_quota_bounds_the_affinity_mask(tmp_path: Path) -> None:
    assert available_cpus(tmp_path / "none") == AFFINITY
    assert available_cpus(_v2(tmp_path / "half", "50000 100000")) == 1  # half a CPU still runs one thread
    assert available_cpus(_v2(tmp_path / "many", f"{(AFFINITY + 8) * 100000} 100000")) == AFFINITY


def test_zero_threads_take_half_the_cpus_and_a_request_wins(tmp_path: Path) -> None:
    assert compute_threads(0, _v2(tmp_path / "four", "400000 100000")) == min(2, max(1, AFFINITY // 2))
    assert compute_threads(0, _v2(tmp_path / "one", "100000 100000")) == 1
    assert compute_threads(3, tmp_path) == 3
    with pytest.raises(InvalidArgument):
        compute_threads(-1)
