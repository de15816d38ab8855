"""Benchmark of the sparse-depth cache: CPU seconds per sample read, uncached, cold and warm.

Runs as `python -m priormap_apps.bench.data --data ROOT` (or as a `priormap bench` part: `add_arguments`
and `run`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.splits import SampleKey, build_index
from priormap.errors import InvalidArgument


@dataclass(frozen=True)
class ReadTiming:
    """One pass of sample reads.

    Attributes:
        cpu_s_per_sample: process CPU time (all threads) per `read_sample`.
        wall_s_per_sample: wall-clock time per `read_sample`.
    """

    cpu_s_per_sample: float
    wall_s_per_sample: float


@dataclass(frozen=True)
class DepthCacheTiming:
    """Sample reads without the depth cache, with an empty one (cold) and with a filled one (warm).

    Attributes:
        samples: reads per pass.
        uncached: reads with `depth_cache_dir=None`, as before the cache.
        cold: reads that compute and store every entry.
        warm: reads that find every entry.
        entry_mb: mean size of one sweep's entry.
    """

    samples: int
    uncached: ReadTiming
    cold: ReadTiming
    warm: ReadTiming
    entry_mb: float


def _open_logs(reader: AV2Reader, keys: Sequence[SampleKey]) -> None:
    """Read what a reader reads once per log, so that a pass times only per-sample work."""
    for log_id in dict.fromkeys(k.log_id for k in keys):
        reader.calibration(log_id)
        if reader.config.read_boxes:
            reader.annotations(log_id)
        if reader.config.read_map:
            reader.vector_map(log_id)


def time_reads(root: Path, split: str, keys: Sequence[SampleKey], config: ReaderConfig) -> ReadTiming:
    """Read `keys` once with a fresh reader of `config`; per-log files are read before the clock starts."""
    reader = AV2Reader(root, split, config)
    _open_logs(reader, keys)
    cpu, wall = time.process_time(), time.perf_counter()
    for key in keys:
        reader.read_sample(key.log_id, key.timestamp_ns)
    n = len(keys)
    return ReadTiming((time.process_time() - cpu) / n, (time.perf_counter() - wall) / n)


def time_depth_cache(
    root: Path, split: str, keys: Sequence[SampleKey], config: ReaderConfig, cache_dir: Path
) -> DepthCacheTiming:
    """Time `keys` read uncached, then cold and warm with a depth cache at `cache_dir`.

    Raises:
        InvalidArgument: no keys, or `cache_dir` already holds entries (the cold pass would not be cold).
    """
    if not keys:
        raise InvalidArgument("keys", "no samples to read")
    if cache_dir.exists() and any(cache_dir.rglob("*.npz")):
        raise InvalidArgument("cache_dir", f"{cache_dir} already holds entries")
    with_cache = dataclasses.replace(config, depth_cache_dir=cache_dir)
    uncached = time_reads(root, split, keys, dataclasses.replace(config, depth_cache_dir=None))
    cold = time_reads(root, split, keys, with_cache)
    warm = time_reads(root, split, keys, with_cache)
    entries = list(cache_dir.rglob("*.npz"))
    entry_mb = sum(p.stat().st_size for p in entries) / max(len(entries), 1) / 1e6
    return DepthCacheTiming(len(keys), uncached, cold, warm, entry_mb)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the depth-cache benchmark."""
    parser.add_argument("--data", type=Path, required=True, help="AV2-layout dataset root")
    parser.add_argument("--split", default="train", help="split directory")
    parser.add_argument("--samples", type=int, default=20, help="sample reads per pass")
    parser.add_argument("--interval", type=int, default=1, help="keep every n-th sweep of a log")
    parser.add_argument(
        "--depth-only", action="store_true", help="read only the depth (no images, boxes or map GT)"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")


def run(args: argparse.Namespace) -> int:
    """Time the three passes with a temporary cache and print the result as JSON and as a table."""
    if args.samples <= 0:
        raise InvalidArgument("samples", "--samples must be positive")
    config = ReaderConfig()
    if args.depth_only:
        config = ReaderConfig(read_images=False, read_map=False, read_boxes=False)
    keys = build_index(AV2Reader(args.data, args.split, config), interval=args.interval, with_images=True)
    with tempfile.TemporaryDirectory(prefix="priormap-bench-depth-") as tmp:
        timing = time_depth_cache(args.data, args.split, keys[: args.samples], config, Path(tmp) / "depth")
    result = {"benchmark": "depth_cache", "depth_only": bool(args.depth_only), **dataclasses.asdict(timing)}
    print(json.dumps(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'pass':<10}{'cpu_s/sample':>14}{'wall_s/sample':>15}")
    for name in ("uncached", "cold", "warm"):
        t: ReadTiming = getattr(timing, name)
        print(f"{name:<10}{t.cpu_s_per_sample:>14.4f}{t.wall_s_per_sample:>15.4f}")
    print(f"{timing.samples} samples, {timing.entry_mb:.2f} MB per cached sweep")
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="python -m priormap_apps.bench.data", description=__doc__)
    add_arguments(_parser)
    raise SystemExit(run(_parser.parse_args()))
