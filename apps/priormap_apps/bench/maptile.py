"""`priormap bench maptile`: patch latency, bytes and throughput of the map-tile service.

Builds (or reuses) a synthetic map of realistic density and runs one of two studies:
    * with one `--traversals` count, the latency study (`maptile_latency`): in-process, gRPC, the
      vehicle's tile cache, throughput, a `.npy` baseline, memcpy, and the wire study (`maptile_wire`),
      one patch read in-process, by gRPC, by Arrow Flight and as raw bytes over TCP;
    * with several (`--traversals 10 40 160`), the scaling study (`maptile_scaling`): how retrieval
      scales with traversals per tile, with and without tile compaction.
"Cold" means the service's decoded-layer cache is empty; the operating system's page cache is warm
for both the zarr store and the baseline files (`--drop-caches` drops it first where permitted).
"""

from __future__ import annotations

import argparse
import os
import tempfile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the benchmark."""
    parser.add_argument(
        "--workdir",
        default=os.path.join(tempfile.gettempdir(), "priormap-bench-maptile"),
        help="where the synthetic map and the baseline files are built (reused when present)",
    )
    parser.add_argument("--extent-m", type=float, default=300.0, help="map side length")
    parser.add_argument(
        "--traversals",
        type=int,
        nargs="+",
        default=[10],
        help="traversals per tile; several counts: the scaling study with and without compaction",
    )
    parser.add_argument("--points", type=int, default=40_000, help="points per tile-layer")
    parser.add_argument("--descriptor-dim", type=int, default=64)
    parser.add_argument("--range-m", type=float, default=51.2)
    parser.add_argument("--queries", type=int, default=10, help="queries per measurement")
    parser.add_argument("--clients", type=int, default=8, help="concurrent gRPC clients for throughput")
    parser.add_argument("--throughput-s", type=float, default=8.0)
    parser.add_argument("--skip-grpc", action="store_true", help="no gRPC, Flight or wire measurements")
    parser.add_argument("--wire-repeats", type=int, default=10, help="reads of the one patch, each way")
    parser.add_argument("--chunk-bytes", type=int, help="the service's column chunk size in streams")
    parser.add_argument("--drop-caches", action="store_true", help="drop the OS page cache before cold reads")
    parser.add_argument(
        "--merge-queries", type=int, default=3, help="scaling study: queries with a 0.2 m merge"
    )
    parser.add_argument("--out", help="write the JSON result here")


def run(args: argparse.Namespace) -> int:
    """Run the study the flags ask for and print JSON and a table."""
    if len(args.traversals) > 1:
        from priormap_apps.bench.maptile_scaling import run_scaling

        return run_scaling(args)
    from priormap_apps.bench.maptile_latency import run_latency

    return run_latency(args)
