"""Splits, log lists and the 2 Hz sample index over AV2-layout split directories."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from priormap.data.av2_reader import AV2Reader
from priormap.errors import InvalidArgument, NotFound

SPLITS: Final[tuple[str, ...]] = ("train", "val", "test")
DEFAULT_INTERVAL: Final[int] = 5
"""Keep every 5th sweep: AV2's 10 Hz LiDAR sweeps become 2 Hz samples (StreamMapNet `samples[::5]`)."""


@dataclass(frozen=True)
class SampleKey:
    """Names one sample: a LiDAR sweep of a log in a split."""

    split: str
    log_id: str
    timestamp_ns: int


def read_log_list(path: Path) -> tuple[str, ...]:
    """Log ids from a text file, one per line; blank lines and `#` comments are skipped.

    Raises:
        NotFound: the file does not exist.
        InvalidArgument: a log id repeats, or the list is empty.
    """
    if not path.is_file():
        raise NotFound(str(path), "log list not found")
    ids = [line.split("#", 1)[0].strip() for line in path.read_text().splitlines()]
    ids = [i for i in ids if i]
    if not ids:
        raise InvalidArgument(str(path), "log list is empty")
    if len(set(ids)) != len(ids):
        raise InvalidArgument(str(path), "log list repeats a log id")
    return tuple(ids)


def subsample(timestamps_ns: Sequence[int], interval: int = DEFAULT_INTERVAL) -> list[int]:
    """Every `interval`-th timestamp of a chronologically sorted log, starting with the first."""
    if interval < 1:
        raise InvalidArgument("interval", f"must be >= 1, got {interval}")
    ordered = list(timestamps_ns)
    if ordered != sorted(ordered):
        raise InvalidArgument("timestamps_ns", "must be sorted")
    return ordered[::interval]


def build_index(
    reader: AV2Reader, log_ids: Sequence[str] | None = None, interval: int = DEFAULT_INTERVAL
) -> list[SampleKey]:
    """The samples of a split: every `interval`-th LiDAR sweep of each listed log (all logs if None).

    Raises:
        NotFound: a listed log is not in the split.
    """
    available = set(reader.log_ids())
    chosen = list(log_ids) if log_ids is not None else sorted(available)
    missing = [log for log in chosen if log not in available]
    if missing:
        raise NotFound(str(reader.split_dir), f"logs not in split {reader.split}: {missing[:5]}")
    return [
        SampleKey(reader.split, log_id, ts)
        for log_id in chosen
        for ts in subsample(reader.lidar_timestamps(log_id), interval)
    ]
