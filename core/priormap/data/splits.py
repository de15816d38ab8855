"""Splits, log lists and the 2 Hz sample indices over AV2-layout split directories.

Two indices: `build_index`, the project's own (every 5th sweep of each log, for training and
prediction), and `protocol_index`, the samples StreamMapNet's AV2 map benchmark evaluates.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from priormap.data.av2_reader import AV2Reader
from priormap.errors import InvalidArgument, NotFound

logger = logging.getLogger(__name__)

SPLITS: Final[tuple[str, ...]] = ("train", "val", "test")
DEFAULT_INTERVAL: Final[int] = 5
"""Keep every 5th sweep of each log: AV2's 10 Hz LiDAR sweeps become 2 Hz samples."""
PROTOCOL_INTERVAL: Final[int] = 5
"""StreamMapNet's AV2 dataset `interval` (training and evaluation configs)."""
PROTOCOL_SKIPPED_LOGS: Final[frozenset[str]] = frozenset(
    {
        "01bb304d-7bd8-35f8-bbef-7086b688e35e",
        "453e5558-6363-38e3-bf9b-42b5ba0a6f1d",
        "54bc6dbc-ebfb-3fba-b5b3-57f88b4b79ca",
        "6e106cf8-f6dd-38f6-89c8-9be7a71e7275",
        "75e8adad-50a6-3245-8726-5e612db3d165",
        "af170aac-8465-3d7b-82c5-64147e94af7d",
    }
)
"""The AV2 logs StreamMapNet's annotation builder leaves out by id (its list of failing logs)."""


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


def _chosen_logs(reader: AV2Reader, log_ids: Sequence[str] | None) -> list[str]:
    """`log_ids` (all logs of the split, sorted, if None), each checked to be in the split."""
    available = set(reader.log_ids())
    chosen = list(log_ids) if log_ids is not None else sorted(available)
    missing = [log for log in chosen if log not in available]
    if missing:
        raise NotFound(str(reader.split_dir), f"logs not in split {reader.split}: {missing[:5]}")
    return chosen


def _sweeps_with_images(reader: AV2Reader, log_id: str, listed: bool) -> list[int]:
    """The sweeps `read_sample` can give with images; a listed log without any raises `NotFound`."""
    sweeps = reader.synchronized_timestamps(log_id)
    if sweeps or not reader.lidar_timestamps(log_id):
        return sweeps
    reason = f"log {log_id}: no LiDAR sweep has an image of every ring camera within av2's tolerance"
    if listed:
        raise NotFound(str(reader.log_dir(log_id) / "sensors" / "cameras"), reason)
    logger.warning("%s; the log is left out", reason)
    return sweeps


def _warn_of_sweeps_without_images(reader: AV2Reader, log_id: str) -> None:
    """Name the sweeps of `log_id` whose images an image-reading `reader` cannot give."""
    sweeps = reader.lidar_timestamps(log_id)
    missing = len(sweeps) - len(reader.synchronized_timestamps(log_id))
    if missing:
        logger.warning(
            "log %s: %d of %d sweeps lack an image of some ring camera, so read_sample with images "
            "fails there; build the index with with_images=True to leave them out",
            log_id,
            missing,
            len(sweeps),
        )


def build_index(
    reader: AV2Reader,
    log_ids: Sequence[str] | None = None,
    interval: int = DEFAULT_INTERVAL,
    with_images: bool = False,
) -> list[SampleKey]:
    """The samples of a split: every `interval`-th LiDAR sweep of each listed log (all logs if None).

    Each log starts afresh with its first sweep; the benchmark's samples are `protocol_index`'s.

    Args:
        reader: the split.
        log_ids: the logs, in order (None: all logs of the split, sorted).
        interval: keep every `interval`-th sweep of each log, starting with its first.
        with_images: index only the sweeps `read_sample` can give with images (each ring camera has an
            image within av2's tolerance) before subsampling; a log without any is left out with a
            warning when `log_ids` is None, and refused when it is listed. Without it every sweep is
            indexed, and a reader that reads images warns of each log whose images fall short.

    Raises:
        NotFound: a listed log is not in the split, or (`with_images`) gives no sample with images.
    """
    keys = []
    for log_id in _chosen_logs(reader, log_ids):
        if with_images:
            sweeps = _sweeps_with_images(reader, log_id, listed=log_ids is not None)
        else:
            sweeps = reader.lidar_timestamps(log_id)
            if reader.config.read_images:
                _warn_of_sweeps_without_images(reader, log_id)
        keys += [SampleKey(reader.split, log_id, ts) for ts in subsample(sweeps, interval)]
    return keys


def protocol_index(
    reader: AV2Reader, log_ids: Sequence[str] | None = None, interval: int = PROTOCOL_INTERVAL
) -> list[SampleKey]:
    """The samples StreamMapNet's AV2 map benchmark evaluates (its annotation builder and dataset).

    The rule, step by step:

    1. The logs in the order given (StreamMapNet: the order of its split's log list; None here: all logs
       of the split, sorted by id), less `PROTOCOL_SKIPPED_LOGS`.
    2. Each log's LiDAR sweeps in time order, less the badly synchronised ones: a sweep is kept only when
       each of the 7 ring cameras has an image within av2's tolerance (half a ring-camera frame, 25 ms;
       `AV2Reader.has_ring_images`). A log without images keeps no sweep.
    3. The kept sweeps of all logs concatenated, then every `interval`-th of them, starting with the
       first. The count runs across logs, so where a log's samples start depends on the logs before it.

    The images themselves are not read; only the synchronisation database is consulted.

    Raises:
        NotFound: a listed log is not in the split.
        InvalidArgument: `interval` < 1.
    """
    if interval < 1:
        raise InvalidArgument("interval", f"must be >= 1, got {interval}")
    kept = [
        SampleKey(reader.split, log_id, ts)
        for log_id in _chosen_logs(reader, log_ids)
        if log_id not in PROTOCOL_SKIPPED_LOGS
        for ts in reader.synchronized_timestamps(log_id)
    ]
    return kept[::interval]
