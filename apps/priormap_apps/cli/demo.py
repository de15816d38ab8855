"""`priormap demo`: the main job on the embedded default (local processes, local store, Zenoh on loopback).

`priormap demo` runs the whole loop (see `priormap_apps.demo`): a synthetic world, the three services, the
prior built by the map-builder worker from images alone, the shipped small model, a held-out drive
replayed with and without the prior, metrics, plots and an HTML report. `priormap demo --maptile-only`
shows the map-tile service alone in seconds: procedural layers written over gRPC, Zenoh `tile updated`
events, patches with the exclusion rules over gRPC, REST and Zenoh.
"""

from __future__ import annotations

import argparse
import json
import shutil
import threading
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `demo` command."""
    demo = subparsers.add_parser("demo", help="run the end-to-end demo on the embedded default")
    demo.add_argument("--workdir", default="./data/demo", help="where the demo's files go")
    demo.add_argument("--fresh", action="store_true", help="render the world again (ignore the cached one)")
    demo.add_argument(
        "--checkpoint", type=Path, default=None, help="perception checkpoint (default: the shipped one)"
    )
    demo.add_argument("--maptile-only", action="store_true", help="only the map-tile service showcase")
    demo.add_argument("--keep", action="store_true", help="--maptile-only: keep an existing store")
    demo.set_defaults(run=_dispatch)


def _dispatch(args: argparse.Namespace) -> int:
    if args.maptile_only:
        return _run(args)
    import dataclasses

    from priormap_apps.demo import DemoConfig, run_demo

    config = DemoConfig(workdir=Path(args.workdir), fresh=args.fresh)
    if args.checkpoint is not None:
        config = dataclasses.replace(config, checkpoint=args.checkpoint)
    return run_demo(config)


def _say(message: str) -> None:
    print(f"[demo] {message}", flush=True)


def _run(args: argparse.Namespace) -> int:
    import httpx
    import numpy as np
    import zenoh

    from priormap import keys, wire
    from priormap.geometry import SE3
    from priormap.mapformat import TileKey
    from priormap.processes import ServiceProcess, free_port
    from priormap.retrieval import PatchQuery
    from priormap.transport import zenoh_config
    from priormap_client import MapTileClient
    from priormap_maptile.synthetic import synthetic_traversal

    workdir = Path(args.workdir) / "maptile-only"
    store = workdir / "map.zarr"
    if store.exists() and not args.keep:
        shutil.rmtree(store)
    workdir.mkdir(parents=True, exist_ok=True)
    grpc_port, http_port, zenoh_port = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    token = "demo-write-token"
    _say(
        f"starting the map-tile service (store {store}, gRPC :{grpc_port}, REST :{http_port}, "
        f"Zenoh {endpoint})"
    )
    maptile = ServiceProcess(
        "maptile",
        [
            "serve",
            "maptile",
            "--store",
            str(store),
            "--grpc-port",
            str(grpc_port),
            "--http-port",
            str(http_port),
            "--zenoh-listen",
            endpoint,
        ],
        workdir / "maptile.log",
        env={"PRIORMAP_MAPTILE_WRITE_TOKEN": token},
    )
    started = time.perf_counter()
    try:
        target = f"127.0.0.1:{grpc_port}"
        maptile.wait_healthy(target, timeout_s=60.0)
        events: list[dict[str, Any]] = []
        lock = threading.Lock()

        def on_event(sample: Any) -> None:
            with lock:
                events.append(json.loads(sample.payload.to_bytes()))

        with (
            zenoh.open(zenoh_config("peer", [endpoint], [], False)) as session,
            MapTileClient(target, token=token) as client,
        ):
            session.declare_subscriber(keys.TILE_EVENTS_ALL, on_event)
            time.sleep(0.5)
            # Four drives over a 150 m x 150 m area; drive 3 is 60 s after drive 2 (temporally adjacent).
            tiles = [TileKey("SYN", tx, ty) for tx in range(-1, 2) for ty in range(-1, 2)]
            hour = 3600 * 10**9
            t0 = 1_700_000_000 * 10**9
            starts = {0: t0, 1: t0 + 26 * hour, 2: t0 + 50 * hour, 3: t0 + 50 * hour + 60 * 10**9}
            for i, start in starts.items():
                meta, layers = synthetic_traversal(
                    i, city="SYN", tiles=tiles, points_per_tile=20_000, start_time_ns=start - i * hour
                )
                begun = time.perf_counter()
                info = client.ingest_traversal(meta, layers)
                _say(
                    f"ingested {meta.traversal_id} ({info.point_count} points, {len(info.tiles)} tiles) "
                    f"in {time.perf_counter() - begun:.2f} s"
                )
            time.sleep(0.5)
            with lock:
                commit_events = [e for e in events if e["kind"] == "commit"]
            _say(f"received {len(commit_events)} Zenoh 'tile updated' events")

            query_time = starts[2] + 10 * 10**9  # while drive 2 is on the road
            pose = SE3.from_yaw(0.6, np.array([12.0, -8.0, 0.0]))
            rows = []
            for label, query in (
                ("all traversals", PatchQuery(city="SYN", city_T_ego=pose, range_m=51.2)),
                (
                    "drive 2 live: exclude log + 120 s",
                    PatchQuery(
                        city="SYN",
                        city_T_ego=pose,
                        range_m=51.2,
                        query_time_ns=query_time,
                        current_log_id="log-0002",
                    ),
                ),
                (
                    "... and the 1 largest layer per tile",
                    PatchQuery(
                        city="SYN",
                        city_T_ego=pose,
                        range_m=51.2,
                        query_time_ns=query_time,
                        current_log_id="log-0002",
                        layer_policy="largest_k",
                        k=1,
                    ),
                ),
                (
                    "... merged into 0.2 m voxels",
                    PatchQuery(
                        city="SYN",
                        city_T_ego=pose,
                        range_m=51.2,
                        query_time_ns=query_time,
                        current_log_id="log-0002",
                        merge_voxel_m=0.2,
                    ),
                ),
                (
                    "geometry only (no descriptors)",
                    PatchQuery(
                        city="SYN", city_T_ego=pose, range_m=51.2, columns=("xyz_ego", "confidence", "rgb")
                    ),
                ),
            ):
                begun = time.perf_counter()
                patch = client.get_patch(query)
                elapsed = time.perf_counter() - begun
                used = (
                    sorted({pl.layer.traversal_id for pl in patch.layers})
                    if not patch.merged
                    else ["(merged)"]
                )
                rows.append(
                    (label, patch.point_count, patch.nbytes, elapsed, used, patch.excluded_traversal_ids)
                )
            print()
            print(
                f"{'query (R = 51.2 m, gRPC)':<40} {'points':>9} {'MB':>7} {'ms':>7}  "
                "traversals used / excluded"
            )
            for label, points, nbytes, elapsed, used, excluded in rows:
                print(
                    f"{label:<40} {points:>9} {nbytes / 1e6:>7.1f} {elapsed * 1e3:>7.0f}  "
                    f"{','.join(used)} / {','.join(excluded) or '-'}"
                )
            print()
            replies = list(
                session.get(
                    keys.PATCH_QUERYABLE,
                    timeout=10.0,
                    payload=wire.query_to_proto(
                        PatchQuery(city="SYN", city_T_ego=pose, range_m=20.0, columns=("xyz_ego", "rgb"))
                    ).SerializeToString(),
                )
            )
            reply = replies[0].ok if replies else None
            if reply is None:
                raise RuntimeError("the Zenoh patch query got no answer")
            zpatch = wire.patch_from_blob(reply.payload.to_bytes())
            _say(f"Zenoh patch query (R = 20 m, no descriptors): {zpatch.point_count} points")
        with httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10) as http:
            catalog = http.get("/v1/catalog").json()
            coverage = http.get("/v1/coverage", params={"city": "SYN"}).json()
            counts = [c["traversal_count"] for c in coverage]
            _say(
                f"REST catalog: {len(catalog)} traversals; coverage: {min(counts)}-{max(counts)} "
                f"traversals over {len(coverage)} tiles; docs at http://127.0.0.1:{http_port}/docs"
            )
    finally:
        maptile.stop()
    _say(f"stopped all services; done in {time.perf_counter() - started:.1f} s (logs in {workdir})")
    return 0
