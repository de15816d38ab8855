"""`priormap bench maptile`: patch latency, bytes and throughput of the map-tile service.

Builds (or reuses) a synthetic map of realistic density and measures, in one run:
    * in-process retrieval, warm (decoded layers cached) and cold (empty service cache);
    * the same over gRPC on loopback against a real service process (warm and cold servers);
    * throughput with several concurrent gRPC clients;
    * the baseline layout of one `.npy` per (tile, traversal) with float32 columns, read by `np.load`
      and filtered in numpy (the public DualViewMapDet loader's layout);
    * the memcpy time of the returned bytes (the floor any retrieval pays).
"Cold" means the service's decoded-layer cache is empty; the operating system's page cache is warm
for both the zarr store and the baseline files (`--drop-caches` drops it first where permitted).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from priormap.geometry import SE3, transform_points_f32
from priormap.mapformat import TILE_SIZE_M, TileKey
from priormap.retrieval import PatchQuery
from priormap.typing import NDArrayF32


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the benchmark."""
    parser.add_argument(
        "--workdir",
        default=os.path.join(tempfile.gettempdir(), "priormap-bench-maptile"),
        help="where the synthetic map and the baseline files are built (reused when present)",
    )
    parser.add_argument("--extent-m", type=float, default=300.0, help="map side length")
    parser.add_argument("--traversals", type=int, default=10, help="traversals per tile")
    parser.add_argument("--points", type=int, default=40_000, help="points per tile-layer")
    parser.add_argument("--descriptor-dim", type=int, default=64)
    parser.add_argument("--range-m", type=float, default=51.2)
    parser.add_argument("--queries", type=int, default=10, help="queries per measurement")
    parser.add_argument("--clients", type=int, default=8, help="concurrent gRPC clients for throughput")
    parser.add_argument("--throughput-s", type=float, default=8.0)
    parser.add_argument("--skip-grpc", action="store_true")
    parser.add_argument("--drop-caches", action="store_true", help="drop the OS page cache before cold reads")
    parser.add_argument("--out", help="write the JSON result here")


def _log(message: str) -> None:
    print(f"[bench maptile] {message}", file=sys.stderr, flush=True)


def _build(args: argparse.Namespace) -> tuple[Path, Path, list[TileKey]]:
    """The zarr store and the .npy baseline of the same synthetic layers."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_traversal

    key = hashlib.sha1(
        f"{args.extent_m}-{args.traversals}-{args.points}-{args.descriptor_dim}".encode()
    ).hexdigest()[:10]
    root = Path(args.workdir) / key
    store_path, npy_dir = root / "map.zarr", root / "npy"
    n_tiles = max(1, math.ceil(args.extent_m / TILE_SIZE_M))
    half = n_tiles // 2
    tiles = [
        TileKey("SYN", tx, ty) for tx in range(-half, n_tiles - half) for ty in range(-half, n_tiles - half)
    ]
    done = root / "complete"
    if done.exists():
        _log(f"reusing {root}")
        return store_path, npy_dir, tiles
    _log(f"building {len(tiles)} tiles x {args.traversals} traversals x {args.points} points in {root}")
    npy_dir.mkdir(parents=True, exist_ok=True)
    service = MapTileService(MapStore(str(store_path), descriptor_dim=args.descriptor_dim), cache_bytes=0)
    try:
        for i in range(args.traversals):
            start = time.perf_counter()
            meta, layers = synthetic_traversal(
                i, city="SYN", tiles=tiles, points_per_tile=args.points, descriptor_dim=args.descriptor_dim
            )
            session = service.begin_traversal(meta)
            ids = []
            for tile, points in layers.items():
                ids.append(service.put_layer(session, tile, points).layer_id)
                table = np.concatenate(
                    [
                        points.xyz_city,
                        points.confidence[:, None].astype(np.float32),
                        points.rgb.astype(np.float32),
                        points.descriptor.astype(np.float32),
                    ],
                    axis=1,
                )
                np.save(npy_dir / f"{tile.tx}_{tile.ty}_{meta.traversal_id}.npy", table)
            service.commit_traversal(session, ids)
            _log(f"traversal {i + 1}/{args.traversals} in {time.perf_counter() - start:.1f} s")
    finally:
        service.close()
    done.write_text("ok")
    return store_path, npy_dir, tiles


def _poses(args: argparse.Namespace, count: int, seed: int) -> list[SE3]:
    rng = np.random.default_rng(seed)
    inner = max(0.0, args.extent_m / 2 - args.range_m - 1.0)
    return [
        SE3.from_yaw(
            float(rng.uniform(-math.pi, math.pi)),
            np.array([rng.uniform(-inner, inner), rng.uniform(-inner, inner), 0.0]),
        )
        for _ in range(count)
    ]


def _stats(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    return {"p50_ms": statistics.median(ordered) * 1e3, "p99_ms": p99 * 1e3, "n": len(ordered)}


def _drop_caches(enabled: bool) -> bool:
    if not enabled:
        return False
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def _baseline_patch(npy_dir: Path, pose: SE3, range_m: float, traversals: list[str]) -> dict[str, np.ndarray]:
    """The .npy baseline: load every file of the tiles in range, L-infinity mask, transform."""
    cx, cy = float(pose.translation[0]), float(pose.translation[1])
    from priormap.mapformat import tiles_in_square

    parts = []
    for tile in tiles_in_square("SYN", cx, cy, range_m):
        for traversal in traversals:
            path = npy_dir / f"{tile.tx}_{tile.ty}_{traversal}.npy"
            if not path.exists():
                continue
            table = np.load(path)
            x, y = table[:, 0].astype(np.float64), table[:, 1].astype(np.float64)
            parts.append(table[(np.abs(x - cx) <= range_m) & (np.abs(y - cy) <= range_m)])
    table = np.concatenate(parts)
    xyz: NDArrayF32 = np.ascontiguousarray(table[:, :3])
    return {"xyz_ego": transform_points_f32(pose.inverse(), xyz), "features": table[:, 3:]}


def _memcpy_s(nbytes: int, repeats: int = 5) -> tuple[float, float]:
    """Seconds to copy `nbytes` into a new buffer and into an already-touched one.

    The first is what any retrieval that returns fresh arrays pays (page faults included), the second
    the bandwidth floor.
    """
    src = np.ones(nbytes, dtype=np.uint8)
    fresh, hot = [], []
    dst = np.empty_like(src)
    for _ in range(repeats):
        start = time.perf_counter()
        copy = src.copy()
        fresh.append(time.perf_counter() - start)
        del copy
        start = time.perf_counter()
        np.copyto(dst, src)
        hot.append(time.perf_counter() - start)
    return statistics.median(fresh), min(hot)


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve(store: Path, cache_bytes: int, log_path: Path) -> tuple[subprocess.Popen[bytes], str]:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    port, http = _free_port(), _free_port()
    env = dict(
        os.environ, PRIORMAP_MAPTILE_CACHE_BYTES=str(cache_bytes), PRIORMAP_MAPTILE_REFRESH_INTERVAL_S="0"
    )
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "priormap.cli.main",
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
            stdout=log,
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


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def run(args: argparse.Namespace) -> int:
    """Run every measurement and print JSON and a table."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    store_path, npy_dir, tiles = _build(args)
    traversals = [f"trav-{i:04d}" for i in range(args.traversals)]
    poses = _poses(args, args.queries, seed=1)
    result: dict[str, Any] = {
        "map": {
            "tiles": len(tiles),
            "traversals_per_tile": args.traversals,
            "points_per_layer": args.points,
            "descriptor_dim": args.descriptor_dim,
            "range_m": args.range_m,
        },
    }

    def query(pose: SE3) -> PatchQuery:
        return PatchQuery(city="SYN", city_T_ego=pose, range_m=args.range_m)

    # In-process, cold: the decoded-layer cache emptied before each query (the service is warm).
    service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
    service.get_patch(query(poses[0]))  # open the store, start the reader threads
    cold, sizes, points = [], [], []
    dropped = False
    for pose in poses:
        service.cache.clear()
        dropped = _drop_caches(args.drop_caches) or dropped
        start = time.perf_counter()
        patch = service.get_patch(query(pose))
        cold.append(time.perf_counter() - start)
        sizes.append(patch.nbytes)
        points.append(patch.point_count)
    service.close()
    result["page_cache_dropped"] = dropped
    result["bytes_per_patch"] = int(statistics.median(sizes))
    result["points_per_patch"] = int(statistics.median(points))
    result["inprocess_cold"] = _stats(cold)
    _log(
        f"in-process cold p50 {result['inprocess_cold']['p50_ms']:.0f} ms, "
        f"{result['bytes_per_patch'] / 1e6:.0f} MB"
    )

    # In-process, warm: one service, every pose served once to fill the cache, then measured.
    service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
    for pose in poses:
        service.get_patch(query(pose))
    warm = []
    for pose in poses:
        start = time.perf_counter()
        service.get_patch(query(pose))
        warm.append(time.perf_counter() - start)
    service.close()
    result["inprocess_warm"] = _stats(warm)
    _log(f"in-process warm p50 {result['inprocess_warm']['p50_ms']:.0f} ms")

    # The .npy baseline, same poses.
    base, base_bytes = [], []
    for pose in poses:
        _drop_caches(args.drop_caches)
        start = time.perf_counter()
        out = _baseline_patch(npy_dir, pose, args.range_m, traversals)
        base.append(time.perf_counter() - start)
        base_bytes.append(sum(int(a.nbytes) for a in out.values()))
    result["npy_baseline"] = _stats(base)
    result["npy_baseline"]["bytes_per_patch"] = int(statistics.median(base_bytes))
    _log(f"npy baseline p50 {result['npy_baseline']['p50_ms']:.0f} ms")

    fresh, hot = _memcpy_s(result["bytes_per_patch"])
    result["memcpy_ms"] = fresh * 1e3
    result["memcpy_hot_ms"] = hot * 1e3

    if not args.skip_grpc:
        result.update(_grpc_measurements(args, store_path, poses, query))

    goals = {
        "cold_beats_npy": result["inprocess_cold"]["p50_ms"] < result["npy_baseline"]["p50_ms"],
        "warm_within_3x_memcpy": result["inprocess_warm"]["p50_ms"] <= 3 * result["memcpy_ms"],
    }
    if "grpc_warm" in result:
        goals["grpc_within_1.5x_inprocess"] = (
            result["grpc_warm"]["p50_ms"] <= 1.5 * result["inprocess_warm"]["p50_ms"]
        )
    result["goals"] = goals
    text = json.dumps(result, indent=2)
    print(text)
    print(_table(result))
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _grpc_measurements(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], query: Any
) -> dict[str, Any]:
    from priormap_client import MapTileClient

    out: dict[str, Any] = {}
    logs = Path(args.workdir)
    proc, target = _serve(store_path, 0, logs / "bench-cold.log")
    try:
        with MapTileClient(target, timeout_s=120) as client:
            client.get_patch(query(poses[0]))  # connection set-up
            cold = []
            for pose in poses:
                start = time.perf_counter()
                client.get_patch(query(pose))
                cold.append(time.perf_counter() - start)
        out["grpc_cold"] = _stats(cold)
    finally:
        _stop(proc)
    _log(f"gRPC cold p50 {out['grpc_cold']['p50_ms']:.0f} ms")
    proc, target = _serve(store_path, 8 << 30, logs / "bench-warm.log")
    try:
        with MapTileClient(target, timeout_s=120) as client:
            for pose in poses:
                client.get_patch(query(pose))
            warm = []
            for pose in poses:
                start = time.perf_counter()
                client.get_patch(query(pose))
                warm.append(time.perf_counter() - start)
        out["grpc_warm"] = _stats(warm)
        _log(f"gRPC warm p50 {out['grpc_warm']['p50_ms']:.0f} ms")
        # The vehicle-side path: tiles fetched once by differential fetch, every patch cropped locally.
        with MapTileClient(target, timeout_s=120) as client:
            from priormap_client import TileCache

            cache = TileCache(client, "SYN", descriptor_dim=args.descriptor_dim)
            fetch, local = [], []
            for pose in poses:
                start = time.perf_counter()
                cache.update(pose, args.range_m)
                fetch.append(time.perf_counter() - start)
            for pose in poses:
                cache.update(pose, args.range_m)  # differential: nothing new to send
                start = time.perf_counter()
                cache.patch(query(pose))
                local.append(time.perf_counter() - start)
        out["tile_fetch_differential"] = _stats(fetch)
        out["tile_cache_patch_warm"] = _stats(local)
        _log(
            f"client tile cache: fetch p50 {out['tile_fetch_differential']['p50_ms']:.0f} ms, "
            f"local patch p50 {out['tile_cache_patch_warm']['p50_ms']:.0f} ms"
        )
        counts: list[int] = []
        latencies: list[float] = []
        lock = threading.Lock()
        stop_at = time.monotonic() + args.throughput_s

        def client_loop(index: int) -> None:
            with MapTileClient(target, timeout_s=120) as client:
                i = index
                while time.monotonic() < stop_at:
                    start = time.perf_counter()
                    patch = client.get_patch(query(poses[i % len(poses)]))
                    with lock:
                        latencies.append(time.perf_counter() - start)
                        counts.append(patch.nbytes)
                    i += 1

        threads = [threading.Thread(target=client_loop, args=(i,)) for i in range(args.clients)]
        start = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - start
        out["grpc_throughput"] = {
            "clients": args.clients,
            "patches_per_s": len(counts) / elapsed,
            "mb_per_s": sum(counts) / elapsed / 1e6,
            **_stats(latencies),
        }
    finally:
        _stop(proc)
    return out


def _table(result: dict[str, Any]) -> str:
    rows = [
        ("in-process, cold", result["inprocess_cold"]),
        ("in-process, warm", result["inprocess_warm"]),
        (".npy baseline (np.load + numpy)", result["npy_baseline"]),
    ]
    for key, label in (
        ("grpc_cold", "gRPC, cold"),
        ("grpc_warm", "gRPC, warm"),
        ("tile_fetch_differential", "tile fetch over gRPC (changed tiles)"),
        ("tile_cache_patch_warm", "vehicle tile cache, local patch"),
    ):
        if key in result:
            rows.append((label, result[key]))
    lines = [f"{'measurement':<34} {'p50 ms':>9} {'p99 ms':>9}", "-" * 54]
    lines += [f"{name:<34} {r['p50_ms']:>9.1f} {r['p99_ms']:>9.1f}" for name, r in rows]
    lines.append(f"{'memcpy of the returned bytes':<34} {result['memcpy_ms']:>9.1f}")
    lines.append(f"{'  (into a pre-touched buffer)':<34} {result['memcpy_hot_ms']:>9.1f}")
    lines.append(
        f"bytes per patch: {result['bytes_per_patch'] / 1e6:.1f} MB "
        f"({result['points_per_patch']} points); baseline "
        f"{result['npy_baseline']['bytes_per_patch'] / 1e6:.1f} MB"
    )
    if "grpc_throughput" in result:
        t = result["grpc_throughput"]
        lines.append(
            f"throughput, {t['clients']} gRPC clients: {t['patches_per_s']:.2f} patches/s, "
            f"{t['mb_per_s']:.0f} MB/s, p50 {t['p50_ms']:.0f} ms"
        )
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in result["goals"].items()))
    return "\n".join(lines)
