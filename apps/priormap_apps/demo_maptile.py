"""The map-tile service on its own, in seconds (`priormap demo --maptile-only`).

Procedural layers of four drives are written over gRPC, the Zenoh `tile updated` events counted, and
patches read with the exclusion rules over gRPC, Zenoh and REST. Drive 3 starts 60 s after drive 2,
so a query made while drive 2 is on the road excludes both.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.processes import ServiceProcess, free_port
from priormap.retrieval import PatchQuery

CITY = "SYN"
TOKEN = "demo-write-token"
HOUR_NS = 3600 * 10**9
T0_NS = 1_700_000_000 * 10**9
DRIVE_STARTS_NS = {
    0: T0_NS,
    1: T0_NS + 26 * HOUR_NS,
    2: T0_NS + 50 * HOUR_NS,
    3: T0_NS + 50 * HOUR_NS + 60 * 10**9,
}
POINTS_PER_TILE = 20_000


def _say(message: str) -> None:
    print(f"[demo] {message}", flush=True)


@dataclass(frozen=True)
class Endpoints:
    """Where the showcase's map-tile service listens."""

    grpc_port: int
    http_port: int
    zenoh: str

    @property
    def grpc_target(self) -> str:
        """host:port of the gRPC server."""
        return f"127.0.0.1:{self.grpc_port}"


def run_maptile_showcase(workdir: Path, keep: bool = False) -> int:
    """Start the service, write four drives, read patches over every transport, stop; returns 0."""
    workdir = workdir / "maptile-only"
    store = workdir / "map.zarr"
    if store.exists() and not keep:
        shutil.rmtree(store)
    workdir.mkdir(parents=True, exist_ok=True)
    ends = Endpoints(free_port(), free_port(), f"tcp/127.0.0.1:{free_port()}")
    _say(
        f"starting the map-tile service (store {store}, gRPC :{ends.grpc_port}, REST :{ends.http_port}, "
        f"Zenoh {ends.zenoh})"
    )
    maptile = _start_maptile(store, ends, workdir / "maptile.log")
    started = time.perf_counter()
    try:
        maptile.wait_healthy(ends.grpc_target, timeout_s=60.0)
        _grpc_and_zenoh(ends)
        _rest_summary(ends.http_port)
    finally:
        maptile.stop()
    _say(f"stopped all services; done in {time.perf_counter() - started:.1f} s (logs in {workdir})")
    return 0


def _start_maptile(store: Path, ends: Endpoints, log: Path) -> ServiceProcess:
    args = ["serve", "maptile", "--store", str(store), "--grpc-port", str(ends.grpc_port)]
    args += ["--http-port", str(ends.http_port), "--zenoh-listen", ends.zenoh]
    return ServiceProcess("maptile", args, log, env={"PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN})


def _grpc_and_zenoh(ends: Endpoints) -> None:
    """Write the drives while listening to the events, then read patches over gRPC and Zenoh."""
    import zenoh

    from priormap import keys
    from priormap.transport import zenoh_config
    from priormap_client import MapTileClient

    events: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_event(sample: Any) -> None:
        with lock:
            events.append(json.loads(sample.payload.to_bytes()))

    with (
        zenoh.open(zenoh_config("peer", [ends.zenoh], [], False)) as session,
        MapTileClient(ends.grpc_target, token=TOKEN) as client,
    ):
        session.declare_subscriber(keys.TILE_EVENTS_ALL, on_event)
        time.sleep(0.5)
        expected = _ingest_drives(client)
        deadline = time.monotonic() + 5.0
        while True:  # events are asynchronous: wait for one per written tile, briefly
            with lock:
                commits = [e for e in events if e["kind"] == "commit"]
            if len(commits) >= expected or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        _say(f"received {len(commits)} Zenoh 'tile updated' events")
        pose = SE3.from_yaw(0.6, np.array([12.0, -8.0, 0.0]))
        _print_patch_table(client, pose)
        _zenoh_patch(session, pose)


def _ingest_drives(client: Any) -> int:
    """Four drives over a 150 m x 150 m area (3 x 3 tiles); returns the tiles written (one event each)."""
    from priormap_maptile.synthetic import synthetic_traversal

    tiles = [TileKey(CITY, tx, ty) for tx in range(-1, 2) for ty in range(-1, 2)]
    for i, start in DRIVE_STARTS_NS.items():
        meta, layers = synthetic_traversal(
            i, city=CITY, tiles=tiles, points_per_tile=POINTS_PER_TILE, start_time_ns=start - i * HOUR_NS
        )
        begun = time.perf_counter()
        info = client.ingest_traversal(meta, layers)
        _say(
            f"ingested {meta.traversal_id} ({info.point_count} points, {len(info.tiles)} tiles) "
            f"in {time.perf_counter() - begun:.2f} s"
        )
    return len(DRIVE_STARTS_NS) * len(tiles)


def showcase_queries(pose: SE3) -> list[tuple[str, PatchQuery]]:
    """The patch queries the showcase compares, each with its label."""
    live: dict[str, Any] = {"query_time_ns": DRIVE_STARTS_NS[2] + 10 * 10**9, "current_log_id": "log-0002"}

    def query(**extra: Any) -> PatchQuery:
        return PatchQuery(city=CITY, city_T_ego=pose, range_m=51.2, **extra)

    return [
        ("all traversals", query()),
        ("drive 2 live: exclude log + 120 s", query(**live)),
        ("... and the 1 largest layer per tile", query(**live, layer_policy="largest_k", k=1)),
        ("... merged into 0.2 m voxels", query(**live, merge_voxel_m=0.2)),
        ("geometry only (no descriptors)", query(columns=("xyz_ego", "confidence", "rgb"))),
    ]


def _print_patch_table(client: Any, pose: SE3) -> None:
    print()
    print(f"{'query (R = 51.2 m, gRPC)':<40} {'points':>9} {'MB':>7} {'ms':>7}  traversals used / excluded")
    for label, query in showcase_queries(pose):
        begun = time.perf_counter()
        patch = client.get_patch(query)
        elapsed = time.perf_counter() - begun
        used = ["(merged)"] if patch.merged else sorted({pl.layer.traversal_id for pl in patch.layers})
        excluded = ",".join(patch.excluded_traversal_ids) or "-"
        print(
            f"{label:<40} {patch.point_count:>9} {patch.nbytes / 1e6:>7.1f} {elapsed * 1e3:>7.0f}  "
            f"{','.join(used)} / {excluded}"
        )
    print()


def _zenoh_patch(session: Any, pose: SE3) -> None:
    from priormap import keys, wire

    query = PatchQuery(city=CITY, city_T_ego=pose, range_m=20.0, columns=("xyz_ego", "rgb"))
    payload = wire.query_to_proto(query).SerializeToString()
    replies = list(session.get(keys.PATCH_QUERYABLE, timeout=10.0, payload=payload))
    reply = replies[0].ok if replies else None
    if reply is None:
        raise RuntimeError("the Zenoh patch query got no answer")
    patch = wire.patch_from_blob(reply.payload.to_bytes())
    _say(f"Zenoh patch query (R = 20 m, no descriptors): {patch.point_count} points")


def _rest_summary(http_port: int) -> None:
    import httpx

    with httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10) as http:
        catalog = http.get("/v1/catalog").json()
        coverage = http.get("/v1/coverage", params={"city": CITY}).json()
    counts = [c["traversal_count"] for c in coverage]
    _say(
        f"REST catalog: {len(catalog)} traversals; coverage: {min(counts)}-{max(counts)} "
        f"traversals over {len(coverage)} tiles; docs at http://127.0.0.1:{http_port}/docs"
    )
