"""What the maptile studies share: the synthetic map's tiles and poses, timings, the report, a service.

The service runs as its own process on loopback, as a vehicle would reach it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from priormap.geometry import SE3
from priormap.mapformat import TILE_SIZE_M, TileKey


def log(message: str) -> None:
    """A progress line on stderr."""
    print(f"[bench maptile] {message}", file=sys.stderr, flush=True)


def synthetic_tiles(args: argparse.Namespace) -> list[TileKey]:
    """The tiles of the synthetic map, centred on the origin."""
    n_tiles = max(1, math.ceil(args.extent_m / TILE_SIZE_M))
    half = n_tiles // 2
    return [
        TileKey("SYN", tx, ty) for tx in range(-half, n_tiles - half) for ty in range(-half, n_tiles - half)
    ]


def random_poses(args: argparse.Namespace, count: int, seed: int) -> list[SE3]:
    """`count` ego poses inside the map, far enough from its edge for a full patch."""
    rng = np.random.default_rng(seed)
    inner = max(0.0, args.extent_m / 2 - args.range_m - 1.0)
    return [
        SE3.from_yaw(
            float(rng.uniform(-math.pi, math.pi)),
            np.array([rng.uniform(-inner, inner), rng.uniform(-inner, inner), 0.0]),
        )
        for _ in range(count)
    ]


def latency_stats(samples: list[float]) -> dict[str, float]:
    """Median and 99th percentile, in ms, of times in seconds, and their count."""
    ordered = sorted(samples)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    return {"p50_ms": statistics.median(ordered) * 1e3, "p99_ms": p99 * 1e3, "n": len(ordered)}


def drop_page_cache(enabled: bool) -> bool:
    """Drop the OS page cache when enabled and permitted; whether it was dropped."""
    if not enabled:
        return False
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def print_report(result: dict[str, Any], table: str, out: str | None) -> int:
    """Print the result as JSON and as a table; write the JSON to `out` when given."""
    text = json.dumps(result, indent=2)
    print(text)
    print(table)
    if out:
        Path(out).write_text(text + "\n")
    return 0


def free_port() -> int:
    """A TCP port free on loopback now."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(
    store: Path, cache_bytes: int, log_path: Path, flight_port: int = 0, chunk_bytes: int | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """A service process on loopback (with Arrow Flight on `flight_port` when given); its gRPC target."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    port, http = free_port(), free_port()
    env = dict(
        os.environ, PRIORMAP_MAPTILE_CACHE_BYTES=str(cache_bytes), PRIORMAP_MAPTILE_REFRESH_INTERVAL_S="0"
    )
    if flight_port:
        env.update(PRIORMAP_MAPTILE_FLIGHT_ENABLED="true", PRIORMAP_MAPTILE_FLIGHT_PORT=str(flight_port))
    if chunk_bytes:
        env["PRIORMAP_MAPTILE_CHUNK_BYTES"] = str(chunk_bytes)
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "priormap_apps.cli.main",
                "serve",
                "maptile",
                "--store",
                str(store),
                "--grpc-port",
                str(port),
                "--http-port",
                str(http),
                "--no-zenoh",
            ],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=env,
        )
    target = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while True:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"bench server failed: {log_path.read_text(errors='replace')[-2000:]}")
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == 1:
                    return proc, target
            except grpc.RpcError:
                time.sleep(0.2)


def stop_process(proc: subprocess.Popen[bytes]) -> None:
    """Terminate a process; kill it when it has not exited in 10 s."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
