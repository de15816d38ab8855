"""The latency study of `priormap bench maptile`: patches of one map served every way a vehicle gets them.

In-process retrieval, warm (decoded layers cached) and cold (empty service cache); the same over gRPC on
loopback against a real service process (warm and cold servers); the vehicle's tile cache; throughput
with several concurrent gRPC clients; the baseline layout of one `.npy` per (tile, traversal) with
float32 columns, read by `np.load` and filtered in numpy (the public DualViewMapDet loader's layout);
the memcpy time of the returned bytes (the floor any retrieval pays); and the wire study.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from priormap.geometry import SE3, transform_points_f32
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap.typing import NDArrayF32
from priormap_apps.bench.maptile_common import (
    drop_page_cache,
    latency_stats,
    log,
    print_report,
    random_poses,
    start_service,
    stop_process,
    synthetic_tiles,
)
from priormap_apps.bench.maptile_wire import wire_comparison, wire_table

Query = Callable[[SE3], PatchQuery]
"""The patch query of the study at a pose."""


def _build(args: argparse.Namespace, traversal_count: int) -> tuple[Path, Path, list[TileKey]]:
    """The zarr store and the .npy baseline of the same synthetic layers."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_traversal

    key = hashlib.sha1(
        f"{args.extent_m}-{traversal_count}-{args.points}-{args.descriptor_dim}".encode()
    ).hexdigest()[:10]
    root = Path(args.workdir) / key
    store_path, npy_dir = root / "map.zarr", root / "npy"
    tiles = synthetic_tiles(args)
    done = root / "complete"
    if done.exists():
        log(f"reusing {root}")
        return store_path, npy_dir, tiles
    log(f"building {len(tiles)} tiles x {traversal_count} traversals x {args.points} points in {root}")
    npy_dir.mkdir(parents=True, exist_ok=True)
    service = MapTileService(MapStore(str(store_path), descriptor_dim=args.descriptor_dim), cache_bytes=0)
    try:
        for i in range(traversal_count):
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
            log(f"traversal {i + 1}/{traversal_count} in {time.perf_counter() - start:.1f} s")
    finally:
        service.close()
    done.write_text("ok")
    return store_path, npy_dir, tiles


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


def timed_pair(index: int, first: Callable[[], object], second: Callable[[], object]) -> tuple[float, float]:
    """Seconds each of two calls takes, run one after the other; the order alternates with `index`.

    Timing two things side by side this way leaves neither the one that pays for what ran before.
    """
    order = (0, 1) if index % 2 == 0 else (1, 0)
    calls = (first, second)
    seconds = [0.0, 0.0]
    for k in order:
        start = time.perf_counter()
        calls[k]()
        seconds[k] = time.perf_counter() - start
    return seconds[0], seconds[1]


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


def run_latency(args: argparse.Namespace) -> int:
    """Every measurement of one map of `--traversals` traversals per tile; prints JSON and a table."""
    traversal_count = args.traversals[0]
    store_path, npy_dir, tiles = _build(args, traversal_count)
    traversals = [f"trav-{i:04d}" for i in range(traversal_count)]
    poses = random_poses(args, args.queries, seed=1)
    result: dict[str, Any] = {
        "map": {
            "tiles": len(tiles),
            "traversals_per_tile": traversal_count,
            "points_per_layer": args.points,
            "descriptor_dim": args.descriptor_dim,
            "range_m": args.range_m,
        },
    }

    def query(pose: SE3) -> PatchQuery:
        return PatchQuery(city="SYN", city_T_ego=pose, range_m=args.range_m)

    result.update(_inprocess_cold(args, store_path, poses, query))
    result["inprocess_warm"] = _inprocess_warm(store_path, poses, query)
    result["npy_baseline"] = _npy_baseline(args, npy_dir, poses, traversals)
    fresh, hot = _memcpy_s(result["bytes_per_patch"])
    result["memcpy_ms"] = fresh * 1e3
    result["memcpy_hot_ms"] = hot * 1e3

    if not args.skip_grpc:
        result.update(_grpc_measurements(args, store_path, poses, query))
        result["wire"] = wire_comparison(args, store_path, query(poses[0]))
    result["goals"] = _goals(result)
    return print_report(result, _table(result), args.out)


def _inprocess_cold(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], query: Query
) -> dict[str, Any]:
    """In-process patches with the decoded-layer cache emptied before each query (the service is warm)."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
    service.get_patch(query(poses[0]))  # open the store, start the reader threads
    cold, sizes, points = [], [], []
    dropped = False
    for pose in poses:
        service.cache.clear()
        dropped = drop_page_cache(args.drop_caches) or dropped
        start = time.perf_counter()
        patch = service.get_patch(query(pose))
        cold.append(time.perf_counter() - start)
        sizes.append(patch.nbytes)
        points.append(patch.point_count)
    service.close()
    out: dict[str, Any] = {
        "page_cache_dropped": dropped,
        "bytes_per_patch": int(statistics.median(sizes)),
        "points_per_patch": int(statistics.median(points)),
        "inprocess_cold": latency_stats(cold),
    }
    log(
        f"in-process cold p50 {out['inprocess_cold']['p50_ms']:.0f} ms, {out['bytes_per_patch'] / 1e6:.0f} MB"
    )
    return out


def _inprocess_warm(store_path: Path, poses: list[SE3], query: Query) -> dict[str, Any]:
    """In-process patches of one service, every pose served once to fill the cache, then measured.

    Each patch is timed beside a memcpy of its own bytes into a new buffer, the two in alternating
    order, so their ratio compares them at the same moment of a busy machine.
    """
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
    sizes = [sum(int(a.nbytes) for a in service.get_patch(query(pose)).columns.values()) for pose in poses]
    warm: list[float] = []
    copies: list[float] = []
    for i, (pose, nbytes) in enumerate(zip(poses, sizes, strict=True)):
        src = np.ones(nbytes, dtype=np.uint8)
        t_patch, t_copy = timed_pair(i, partial(service.get_patch, query(pose)), src.copy)
        warm.append(t_patch)
        copies.append(t_copy)
        del src
    service.close()
    stats: dict[str, Any] = latency_stats(warm)
    stats["memcpy_alongside"] = latency_stats(copies)
    stats["x_memcpy"] = stats["p50_ms"] / stats["memcpy_alongside"]["p50_ms"]
    log(f"in-process warm p50 {stats['p50_ms']:.0f} ms = {stats['x_memcpy']:.2f}x a memcpy alongside")
    return stats


def _npy_baseline(
    args: argparse.Namespace, npy_dir: Path, poses: list[SE3], traversals: list[str]
) -> dict[str, float]:
    """The .npy baseline at the same poses: times and the bytes it returns."""
    base, base_bytes = [], []
    for pose in poses:
        drop_page_cache(args.drop_caches)
        start = time.perf_counter()
        out = _baseline_patch(npy_dir, pose, args.range_m, traversals)
        base.append(time.perf_counter() - start)
        base_bytes.append(sum(int(a.nbytes) for a in out.values()))
    stats = latency_stats(base)
    stats["bytes_per_patch"] = int(statistics.median(base_bytes))
    log(f"npy baseline p50 {stats['p50_ms']:.0f} ms")
    return stats


WARM_GOAL_X_MEMCPY = 2.0
"""A warm in-process patch may take at most this many memcpys of its bytes."""
TILE_CACHE_GOAL_X_INPROCESS = 1.1
"""The vehicle tile cache's local patch runs the service's code: the same speed, within 10 %."""


def _goals(result: dict[str, Any]) -> dict[str, bool]:
    """Whether each figure meets its goal (only the goals of the measurements that ran)."""
    goals = {
        "cold_beats_npy": result["inprocess_cold"]["p50_ms"] < result["npy_baseline"]["p50_ms"],
        "warm_within_2x_memcpy": result["inprocess_warm"]["x_memcpy"] <= WARM_GOAL_X_MEMCPY,
    }
    if "grpc_warm" in result:
        goals["grpc_within_1.5x_inprocess"] = (
            result["grpc_warm"]["p50_ms"] <= 1.5 * result["inprocess_warm"]["p50_ms"]
        )
    if "tile_cache_x_inprocess" in result:
        goals[f"tile_cache_within_{TILE_CACHE_GOAL_X_INPROCESS:g}x_inprocess"] = (
            result["tile_cache_x_inprocess"] <= TILE_CACHE_GOAL_X_INPROCESS
        )
    if "wire" in result:
        for path, ratio in result["wire"]["ratio_to_inprocess"].items():
            if path in ("grpc", "flight"):
                goals[f"wire_{path}_within_1.5x_inprocess"] = ratio <= 1.5
    return goals


def _grpc_measurements(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], query: Query
) -> dict[str, Any]:
    """Patches from a cold and a warm server, the vehicle's tile cache, and throughput of many clients."""
    out: dict[str, Any] = {}
    logs = Path(args.workdir)
    proc, target = start_service(store_path, 0, logs / "bench-cold.log", chunk_bytes=args.chunk_bytes)
    try:
        out["grpc_cold"] = _grpc_cold(target, poses, query)
    finally:
        stop_process(proc)
    log(f"gRPC cold p50 {out['grpc_cold']['p50_ms']:.0f} ms")
    proc, target = start_service(store_path, 8 << 30, logs / "bench-warm.log", chunk_bytes=args.chunk_bytes)
    try:
        out["grpc_warm"] = _grpc_warm(target, poses, query)
        log(f"gRPC warm p50 {out['grpc_warm']['p50_ms']:.0f} ms")
        out.update(_tile_cache(args, store_path, target, poses, query))
        out["grpc_throughput"] = _grpc_throughput(args, target, poses, query)
    finally:
        stop_process(proc)
    return out


def _grpc_cold(target: str, poses: list[SE3], query: Query) -> dict[str, float]:
    """Patches over gRPC from a server without a decoded-layer cache."""
    from priormap_client import MapTileClient

    with MapTileClient(target, timeout_s=120) as client:
        client.get_patch(query(poses[0]))  # connection set-up
        cold = []
        for pose in poses:
            start = time.perf_counter()
            client.get_patch(query(pose))
            cold.append(time.perf_counter() - start)
    return latency_stats(cold)


def _grpc_warm(target: str, poses: list[SE3], query: Query) -> dict[str, float]:
    """Patches over gRPC, every pose served once to fill the server's cache, then measured."""
    from priormap_client import MapTileClient

    with MapTileClient(target, timeout_s=120) as client:
        for pose in poses:
            client.get_patch(query(pose))
        warm = []
        for pose in poses:
            start = time.perf_counter()
            client.get_patch(query(pose))
            warm.append(time.perf_counter() - start)
    return latency_stats(warm)


def _tile_cache(
    args: argparse.Namespace, store_path: Path, target: str, poses: list[SE3], query: Query
) -> dict[str, Any]:
    """The vehicle-side path: tiles fetched by differential fetch, every patch cropped locally.

    Each local patch is timed beside the in-process read of the same query in the same process, so
    their ratio compares the two at the same moment of a busy machine. Which of the two goes first
    alternates: the first read after an update runs slower (by up to ~20 % here), whichever it is.
    """
    from priormap_client import MapTileClient, TileCache
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
    try:
        for pose in poses:
            service.get_patch(query(pose))
        with MapTileClient(target, timeout_s=120) as client:
            cache = TileCache(client, "SYN", descriptor_dim=args.descriptor_dim)
            fetch: list[float] = []
            local: list[float] = []
            inprocess: list[float] = []
            for pose in poses:
                start = time.perf_counter()
                cache.update(pose, args.range_m)
                fetch.append(time.perf_counter() - start)
            for i, pose in enumerate(poses):
                cache.update(pose, args.range_m)  # differential: nothing new to send
                t_local, t_service = timed_pair(
                    i, partial(cache.patch, query(pose)), partial(service.get_patch, query(pose))
                )
                local.append(t_local)
                inprocess.append(t_service)
    finally:
        service.close()
    out: dict[str, Any] = {
        "tile_fetch_differential": latency_stats(fetch),
        "tile_cache_patch_warm": latency_stats(local),
        "tile_cache_inprocess_alongside": latency_stats(inprocess),
    }
    ratio = out["tile_cache_patch_warm"]["p50_ms"] / out["tile_cache_inprocess_alongside"]["p50_ms"]
    out["tile_cache_x_inprocess"] = ratio
    log(
        f"client tile cache: fetch p50 {out['tile_fetch_differential']['p50_ms']:.0f} ms, "
        f"local patch p50 {out['tile_cache_patch_warm']['p50_ms']:.0f} ms = {ratio:.2f}x the in-process "
        f"read alongside ({out['tile_cache_inprocess_alongside']['p50_ms']:.0f} ms)"
    )
    return out


def _grpc_throughput(args: argparse.Namespace, target: str, poses: list[SE3], query: Query) -> dict[str, Any]:
    """Patches per second and bytes per second of `--clients` concurrent clients, and their latency."""
    from priormap_client import MapTileClient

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
    return {
        "clients": args.clients,
        "patches_per_s": len(counts) / elapsed,
        "mb_per_s": sum(counts) / elapsed / 1e6,
        **latency_stats(latencies),
    }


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
        ("tile_cache_inprocess_alongside", "  in-process, alongside it"),
    ):
        if key in result:
            rows.append((label, result[key]))
    lines = [f"{'measurement':<34} {'p50 ms':>9} {'p99 ms':>9}", "-" * 54]
    lines += [f"{name:<34} {r['p50_ms']:>9.1f} {r['p99_ms']:>9.1f}" for name, r in rows]
    lines.append(f"{'memcpy of the returned bytes':<34} {result['memcpy_ms']:>9.1f}")
    lines.append(f"{'  (into a pre-touched buffer)':<34} {result['memcpy_hot_ms']:>9.1f}")
    ratio = result["inprocess_warm"]["x_memcpy"]
    alongside = result["inprocess_warm"]["memcpy_alongside"]["p50_ms"]
    lines.append(
        f"warm in-process / memcpy timed alongside ({alongside:.1f} ms): {ratio:.2f}x "
        f"(goal <= {WARM_GOAL_X_MEMCPY:g}x)"
    )
    if "tile_cache_x_inprocess" in result:
        lines.append(
            f"tile cache local patch / in-process alongside: {result['tile_cache_x_inprocess']:.2f}x "
            f"(goal <= {TILE_CACHE_GOAL_X_INPROCESS:g}x)"
        )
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
    if "wire" in result:
        lines += wire_table(result["wire"])
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in result["goals"].items()))
    return "\n".join(lines)
