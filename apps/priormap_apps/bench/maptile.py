"""`priormap bench maptile`: patch latency, bytes and throughput of the map-tile service.

Builds (or reuses) a synthetic map of realistic density and measures, in one run:
    * in-process retrieval, warm (decoded layers cached) and cold (empty service cache);
    * the same over gRPC on loopback against a real service process (warm and cold servers);
    * throughput with several concurrent gRPC clients;
    * the baseline layout of one `.npy` per (tile, traversal) with float32 columns, read by `np.load`
      and filtered in numpy (the public DualViewMapDet loader's layout);
    * the memcpy time of the returned bytes (the floor any retrieval pays);
    * the wire: one patch read in-process, by gRPC `GetPatch`, by Arrow Flight `DoGet` and as its raw
      column bytes over a plain TCP socket on loopback (the floor of any transport), each the same
      number of times, interleaved so that the load of a busy machine falls on all alike; the gRPC and
      Flight patches are checked to equal the in-process one exactly.
"Cold" means the service's decoded-layer cache is empty; the operating system's page cache is warm
for both the zarr store and the baseline files (`--drop-caches` drops it first where permitted).

With several `--traversals` counts (`--traversals 10 40 160`), it measures instead how retrieval scales
with traversals per tile, with and without tile compaction: one store grows through the counts (every
drive revisits the same synthetic scene of each tile, `synthetic_revisit`), and at each count patch time
(cold and warm), bytes, points, the query-time 0.2 m merge and the catalog load are measured over the
traversal layers, then the store is compacted (incrementally after the first count) and measured again.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import shutil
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
from priormap.retrieval import Patch, PatchQuery
from priormap.typing import NDArrayAny, NDArrayF32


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


def _log(message: str) -> None:
    print(f"[bench maptile] {message}", file=sys.stderr, flush=True)


def _tiles(args: argparse.Namespace) -> list[TileKey]:
    """The tiles of the synthetic map, centred on the origin."""
    n_tiles = max(1, math.ceil(args.extent_m / TILE_SIZE_M))
    half = n_tiles // 2
    return [
        TileKey("SYN", tx, ty) for tx in range(-half, n_tiles - half) for ty in range(-half, n_tiles - half)
    ]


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
    tiles = _tiles(args)
    done = root / "complete"
    if done.exists():
        _log(f"reusing {root}")
        return store_path, npy_dir, tiles
    _log(f"building {len(tiles)} tiles x {traversal_count} traversals x {args.points} points in {root}")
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
            _log(f"traversal {i + 1}/{traversal_count} in {time.perf_counter() - start:.1f} s")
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


def _serve(
    store: Path, cache_bytes: int, log_path: Path, flight_port: int = 0, chunk_bytes: int | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """A service process on loopback (with Arrow Flight on `flight_port` when given); its gRPC target."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    port, http = _free_port(), _free_port()
    env = dict(
        os.environ, PRIORMAP_MAPTILE_CACHE_BYTES=str(cache_bytes), PRIORMAP_MAPTILE_REFRESH_INTERVAL_S="0"
    )
    if flight_port:
        env.update(PRIORMAP_MAPTILE_FLIGHT_ENABLED="true", PRIORMAP_MAPTILE_FLIGHT_PORT=str(flight_port))
    if chunk_bytes:
        env["PRIORMAP_MAPTILE_CHUNK_BYTES"] = str(chunk_bytes)
    with open(log_path, "wb") as log:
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

    if len(args.traversals) > 1:
        return _run_scaling(args)
    traversal_count = args.traversals[0]
    store_path, npy_dir, tiles = _build(args, traversal_count)
    traversals = [f"trav-{i:04d}" for i in range(traversal_count)]
    poses = _poses(args, args.queries, seed=1)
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
        result["wire"] = _wire_comparison(args, store_path, query(poses[0]))

    goals = {
        "cold_beats_npy": result["inprocess_cold"]["p50_ms"] < result["npy_baseline"]["p50_ms"],
        "warm_within_3x_memcpy": result["inprocess_warm"]["p50_ms"] <= 3 * result["memcpy_ms"],
    }
    if "grpc_warm" in result:
        goals["grpc_within_1.5x_inprocess"] = (
            result["grpc_warm"]["p50_ms"] <= 1.5 * result["inprocess_warm"]["p50_ms"]
        )
    if "wire" in result:
        for path, ratio in result["wire"]["ratio_to_inprocess"].items():
            if path in ("grpc", "flight"):
                goals[f"wire_{path}_within_1.5x_inprocess"] = ratio <= 1.5
    result["goals"] = goals
    return _report(result, _table(result), args.out)


def _report(result: dict[str, Any], table: str, out: str | None) -> int:
    """Print the result as JSON and as a table; write the JSON to `out` when given."""
    text = json.dumps(result, indent=2)
    print(text)
    print(table)
    if out:
        Path(out).write_text(text + "\n")
    return 0


def _grpc_measurements(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], query: Any
) -> dict[str, Any]:
    from priormap_client import MapTileClient

    out: dict[str, Any] = {}
    logs = Path(args.workdir)
    proc, target = _serve(store_path, 0, logs / "bench-cold.log", chunk_bytes=args.chunk_bytes)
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
    proc, target = _serve(store_path, 8 << 30, logs / "bench-warm.log", chunk_bytes=args.chunk_bytes)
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


# ------------------------------------------------------------------ the wire: one patch, every way

_WIRE_PATHS = {
    "inprocess": "in-process read",
    "grpc": "gRPC GetPatch",
    "flight": "Arrow Flight DoGet",
    "raw_tcp": "raw TCP, column bytes only",
}


def _wire_comparison(args: argparse.Namespace, store_path: Path, query: PatchQuery) -> dict[str, Any]:
    """One patch read `--wire-repeats` times each way, the ways interleaved; times, ratios, equality.

    Beside the wall time of each read, the CPU time it costs the reader and the sending process (Linux;
    means over the repeats), which a busy machine disturbs less.
    """
    from priormap_client import MapTileClient
    from priormap_client.flight import FlightPatchClient
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    logs = Path(args.workdir)
    with contextlib.ExitStack() as stack:
        service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
        stack.callback(service.close)
        reference = service.get_patch(query)
        flight_port = _free_port()
        proc, target = _serve(store_path, 8 << 30, logs / "bench-wire.log", flight_port, args.chunk_bytes)
        stack.callback(_stop, proc)
        sender = _RawTcpSender(reference, logs / "wire-patch.bin")
        stack.callback(sender.close)
        grpc_client = stack.enter_context(MapTileClient(target, timeout_s=120))
        flight_client = stack.enter_context(
            FlightPatchClient(f"grpc+tcp://127.0.0.1:{flight_port}", timeout_s=120)
        )
        reads: dict[str, tuple[Any, int | None]] = {
            "inprocess": (lambda: service.get_patch(query), None),
            "grpc": (lambda: grpc_client.get_patch(query), proc.pid),
            "flight": (lambda: flight_client.get_patch(query), proc.pid),
            "raw_tcp": (sender.receive, sender.proc.pid),
        }
        equal = {name: _same_patch(reads[name][0](), reference) for name in ("grpc", "flight")}
        sender.receive()  # connection set-up of the last path
        times: dict[str, list[float]] = {name: [] for name in reads}
        cpu = {name: [0.0, 0.0] for name in reads}  # reader, sender: seconds in all
        for _ in range(args.wire_repeats):
            for name, (read, pid) in reads.items():
                here, there = time.process_time(), _process_cpu_s(pid)
                start = time.perf_counter()
                read()
                times[name].append(time.perf_counter() - start)
                cpu[name][0] += time.process_time() - here
                cpu[name][1] += _process_cpu_s(pid) - there
    stats = {name: _stats(samples) for name, samples in times.items()}
    for name, (reader, sending) in cpu.items():
        stats[name]["cpu_reader_ms"] = reader / args.wire_repeats * 1e3
        stats[name]["cpu_sender_ms"] = sending / args.wire_repeats * 1e3
    base, floor = stats["inprocess"]["p50_ms"], stats["raw_tcp"]["p50_ms"]
    out = {
        "bytes": reference.nbytes,
        "points": reference.point_count,
        "repeats": args.wire_repeats,
        "paths": stats,
        "ratio_to_inprocess": {name: st["p50_ms"] / base for name, st in stats.items()},
        "ratio_to_raw_tcp": {name: st["p50_ms"] / floor for name, st in stats.items()},
        "equal_to_inprocess": equal,
    }
    _log(
        "wire: "
        + ", ".join(
            f"{name} {st['p50_ms']:.0f} ms ({out['ratio_to_inprocess'][name]:.2f}x)"
            for name, st in stats.items()
        )
    )
    return out


def _process_cpu_s(pid: int | None) -> float:
    """User and system CPU seconds of a process so far (Linux /proc; 0 where it cannot be read)."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _same_patch(got: Patch, want: Patch) -> bool:
    """Exact equality of two patches: columns (dtype, shape, every value) and what the header says."""
    same_columns = got.columns.keys() == want.columns.keys() and all(
        got.columns[n].dtype == a.dtype and np.array_equal(got.columns[n], a) for n, a in want.columns.items()
    )

    def described(patch: Patch) -> tuple[Any, ...]:
        layers = [
            (
                p.layer.layer_id,
                p.layer.traversal_id,
                p.layer.tile,
                p.layer.covers,
                p.row_offset,
                p.point_count,
            )
            for p in patch.layers
        ]
        return (layers, patch.merged, patch.excluded_traversal_ids, patch.tiles_considered)

    return bool(same_columns and described(got) == described(want))


class _RawTcpSender:
    """The floor of any transport: a process that writes a patch's column bytes to each connection.

    No framing, no encoding: `sendall` of the bytes as they lie in memory; the receiver reads them with
    `recv_into` straight into new column arrays of the known shapes.
    """

    def __init__(self, patch: Patch, path: Path) -> None:
        self.columns = {name: (a.dtype, a.shape) for name, a in patch.columns.items()}
        with open(path, "wb") as f:
            for array in patch.columns.values():
                f.write(np.ascontiguousarray(array).data)
        code = "import sys; from priormap_apps.bench.maptile import serve_raw_tcp; serve_raw_tcp(sys.argv[1])"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().decode()
        path.unlink(missing_ok=True)  # the sender holds the bytes in memory now
        if not line.startswith("port "):
            self.close()
            raise RuntimeError("the raw TCP sender did not start")
        self.port = int(line.split()[1])

    def receive(self) -> dict[str, NDArrayAny]:
        """One patch's columns, read from a new connection."""
        import socket

        out = {name: np.empty(shape, dtype) for name, (dtype, shape) in self.columns.items()}
        with socket.create_connection(("127.0.0.1", self.port)) as conn:
            conn.sendall(b"\x01")
            for array in out.values():
                view, got = array.reshape(-1).view(np.uint8).data, 0
                while got < len(view):
                    n = conn.recv_into(view[got:])
                    if n == 0:
                        raise RuntimeError("the raw TCP sender closed early")
                    got += n
        return out

    def close(self) -> None:
        """Stop the sender process."""
        _stop(self.proc)


def serve_raw_tcp(path: str) -> None:
    """The raw sender's process: print `port N`, then send the file's bytes to every connection."""
    import socket

    data = Path(path).read_bytes()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        print(f"port {server.getsockname()[1]}", flush=True)
        while True:
            conn, _ = server.accept()
            with conn, contextlib.suppress(OSError):  # a reader that went away
                if conn.recv(1):
                    conn.sendall(data)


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
    if "wire" in result:
        lines += _wire_table(result["wire"])
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in result["goals"].items()))
    return "\n".join(lines)


def _wire_table(wire: dict[str, Any]) -> list[str]:
    lines = [
        f"wire: one patch of {wire['bytes'] / 1e6:.1f} MB ({wire['points']} points), read {wire['repeats']} "
        "times each way, interleaved:",
        f"  {'path':<28} {'p50 ms':>8} {'p99 ms':>8} {'x in-process':>13} {'x raw TCP':>10} "
        f"{'CPU ms reader+sender':>21}",
    ]
    for name, label in _WIRE_PATHS.items():
        st = wire["paths"][name]
        lines.append(
            f"  {label:<28} {st['p50_ms']:>8.1f} {st['p99_ms']:>8.1f} "
            f"{wire['ratio_to_inprocess'][name]:>12.2f}x {wire['ratio_to_raw_tcp'][name]:>9.2f}x "
            f"{st['cpu_reader_ms']:>12.0f} + {st['cpu_sender_ms']:<6.0f}"
        )
    lines.append(
        "  equal to the in-process patch: "
        + ", ".join(f"{_WIRE_PATHS[k]} {'yes' if v else 'NO'}" for k, v in wire["equal_to_inprocess"].items())
    )
    return lines


# ------------------------------------------------------------------ scaling with traversals per tile


def _run_scaling(args: argparse.Namespace) -> int:
    """Patch cost vs traversals per tile, with and without compaction, on one growing store."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene

    counts = sorted(set(args.traversals))
    root = Path(args.workdir) / "scaling"
    shutil.rmtree(root, ignore_errors=True)  # compaction changes the store: always start afresh
    store_path = root / "map.zarr"
    tiles = _tiles(args)
    seen_fraction = 0.8
    scenes = {t: synthetic_scene(t, round(args.points / seen_fraction), args.descriptor_dim) for t in tiles}
    poses = _poses(args, args.queries, seed=1)
    writer = MapTileService(MapStore(str(store_path), descriptor_dim=args.descriptor_dim), cache_bytes=0)
    rows: list[dict[str, Any]] = []
    written = 0
    try:
        for count in counts:
            start = time.perf_counter()
            while written < count:
                meta, layers = synthetic_revisit(written, scenes, seen_fraction=seen_fraction)
                session = writer.begin_traversal(meta)
                ids = [writer.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
                writer.commit_traversal(session, ids)
                written += 1
            _log(f"{count} traversals per tile written ({time.perf_counter() - start:.1f} s)")
            row: dict[str, Any] = {"traversals": count}
            row["without"] = _measure_scaling(args, store_path, poses, use_merged=False)
            start = time.perf_counter()
            results = writer.compact(min_new_layers=1)
            row["compaction"] = {
                "seconds": time.perf_counter() - start,
                "tiles": len(results),
                "incremental": all(r.action == "incremental" for r in results),
                "voxels_per_tile": statistics.median(r.voxel_count for r in results),
            }
            row["with"] = _measure_scaling(args, store_path, poses, use_merged=True)
            _log(
                f"{count}: warm {row['without']['warm']['p50_ms']:.1f} -> "
                f"{row['with']['warm']['p50_ms']:.1f} ms, cold {row['without']['cold']['p50_ms']:.1f} -> "
                f"{row['with']['cold']['p50_ms']:.1f} ms"
            )
            rows.append(row)
    finally:
        writer.close()
    ratios = _scaling_ratios(rows)
    result: dict[str, Any] = {
        "map": {
            "tiles": len(tiles),
            "points_per_layer": args.points,
            "descriptor_dim": args.descriptor_dim,
            "range_m": args.range_m,
            "queries": args.queries,
            "scene": f"each drive sees {seen_fraction:.0%} of a fixed scene per tile",
        },
        "rows": rows,
        "ratios": ratios,
    }
    result["goals"] = {
        "compacted_cold_within_1.5x": ratios["with"]["cold_p50"] <= 1.5,
        "compacted_warm_within_1.5x": ratios["with"]["warm_p50"] <= 1.5,
    }
    return _report(result, _scaling_table(result), args.out)


def _measure_scaling(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], *, use_merged: bool
) -> dict[str, Any]:
    """Catalog load, cold and warm patches, and the 0.2 m merge, of one service over the store."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    def open_service() -> MapTileService:
        return MapTileService(
            MapStore(str(store_path), create=False), cache_bytes=8 << 30, use_merged_layers=use_merged
        )

    loads = []
    for _ in range(3):
        start = time.perf_counter()
        service = open_service()  # lists and parses every manifest
        loads.append(time.perf_counter() - start)
        service.close()
    service = open_service()
    try:

        def query(pose: SE3, merge_voxel_m: float = 0.0) -> PatchQuery:
            return service.make_query(
                city="SYN", city_T_ego=pose, range_m=args.range_m, merge_voxel_m=merge_voxel_m
            )

        service.get_patch(query(poses[0]))  # start the reader threads
        cold, warm, sizes, points = [], [], [], []
        for pose in poses:
            service.cache.clear()
            start = time.perf_counter()
            patch = service.get_patch(query(pose))
            cold.append(time.perf_counter() - start)
            sizes.append(patch.nbytes)
            points.append(patch.point_count)
        for pose in poses:
            start = time.perf_counter()
            service.get_patch(query(pose))
            warm.append(time.perf_counter() - start)
        merged = []
        for pose in poses[: max(1, args.merge_queries)]:
            start = time.perf_counter()
            service.get_patch(query(pose, 0.2))
            merged.append(time.perf_counter() - start)
    finally:
        service.close()
    return {
        "catalog_load_ms": statistics.median(loads) * 1e3,
        "cold": _stats(cold),
        "warm": _stats(warm),
        "merge_0.2m_warm": _stats(merged),
        "bytes_per_patch": int(statistics.median(sizes)),
        "points_per_patch": int(statistics.median(points)),
    }


def _scaling_ratios(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Each figure at the most traversals over the same figure at the fewest."""
    first, last = rows[0], rows[-1]
    out = {}
    for mode in ("without", "with"):
        a, b = first[mode], last[mode]
        out[mode] = {
            "cold_p50": b["cold"]["p50_ms"] / a["cold"]["p50_ms"],
            "warm_p50": b["warm"]["p50_ms"] / a["warm"]["p50_ms"],
            "merge_0.2m_p50": b["merge_0.2m_warm"]["p50_ms"] / a["merge_0.2m_warm"]["p50_ms"],
            "bytes": b["bytes_per_patch"] / a["bytes_per_patch"],
            "points": b["points_per_patch"] / a["points_per_patch"],
            "catalog_load": b["catalog_load_ms"] / a["catalog_load_ms"],
        }
    return out


def _scaling_table(result: dict[str, Any]) -> str:
    header = (
        f"{'traversals':>10} {'mode':<8} {'cold ms':>8} {'warm ms':>8} {'merge ms':>9} "
        f"{'MB':>7} {'points':>9} {'catalog ms':>10}"
    )
    lines = [header, "-" * len(header)]
    for row in result["rows"]:
        for mode in ("without", "with"):
            m = row[mode]
            lines.append(
                f"{row['traversals']:>10} {mode:<8} {m['cold']['p50_ms']:>8.1f} {m['warm']['p50_ms']:>8.1f} "
                f"{m['merge_0.2m_warm']['p50_ms']:>9.1f} {m['bytes_per_patch'] / 1e6:>7.1f} "
                f"{m['points_per_patch']:>9} {m['catalog_load_ms']:>10.1f}"
            )
        c = row["compaction"]
        lines.append(
            f"{'':>10} compaction of {c['tiles']} tiles: {c['seconds']:.1f} s "
            f"({'incremental' if c['incremental'] else 'from the layers'}), "
            f"{c['voxels_per_tile']:.0f} voxels per tile"
        )
    rows = result["rows"]
    lines.append(f"ratios {rows[-1]['traversals']} / {rows[0]['traversals']} traversals per tile:")
    for mode, r in result["ratios"].items():
        lines.append(
            f"  {mode:<8} cold {r['cold_p50']:.2f}x, warm {r['warm_p50']:.2f}x, "
            f"merge {r['merge_0.2m_p50']:.2f}x, bytes {r['bytes']:.2f}x, points {r['points']:.2f}x, "
            f"catalog load {r['catalog_load']:.2f}x"
        )
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in result["goals"].items()))
    return "\n".join(lines)
