"""Map-tile service process: settings → store → service object → gRPC, REST and Zenoh transports."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from typing import Any

import uvicorn

from priormap_maptile.grpc_server import start_grpc_server
from priormap_maptile.metrics import Metrics
from priormap_maptile.rest import create_app
from priormap_maptile.service import MapTileService
from priormap_maptile.settings import MapTileSettings
from priormap_maptile.store import MapStore, S3Options
from priormap_maptile.zenoh_adapter import ZenohAdapter

log = logging.getLogger("priormap.maptile")


def open_store(settings: MapTileSettings, create: bool = True) -> MapStore:
    """The map store the settings name (created when missing, if `create`)."""
    s3 = S3Options(
        endpoint_url=settings.s3_endpoint_url,
        access_key=settings.s3_access_key.get_secret_value(),
        secret_key=settings.s3_secret_key.get_secret_value(),
        region=settings.s3_region,
    )
    return MapStore(settings.store, s3=s3, create=create, descriptor_dim=settings.descriptor_dim)


def open_service(settings: MapTileSettings) -> MapTileService:
    """The store and the service object the transports share."""
    return MapTileService(
        open_store(settings),
        cache_bytes=settings.cache_bytes,
        exclude_window_s=settings.exclude_window_s,
        max_range_m=settings.max_range_m,
        cities=settings.cities or None,
        max_uploads=settings.max_uploads,
        max_uploads_per_session=settings.max_uploads_per_session,
        upload_buffer_bytes=settings.upload_buffer_bytes,
        max_sessions=settings.max_sessions,
        use_merged_layers=settings.use_merged_layers,
    )


def _start_flight(service: MapTileService, settings: MapTileSettings, metrics: Metrics) -> Any:
    """The Arrow Flight server when enabled (pyarrow is imported only then)."""
    if not settings.flight_enabled:
        return None
    from priormap_maptile.flight_server import start_flight_server

    return start_flight_server(service, settings, metrics)


async def _maintenance(service: MapTileService, settings: MapTileSettings) -> None:
    """Reload the catalog periodically (other replicas) and collect unreferenced layers."""
    await asyncio.to_thread(service.garbage_collect, settings.gc_grace_s)
    if settings.refresh_interval_s <= 0:
        return
    cycles = 0
    while True:
        await asyncio.sleep(settings.refresh_interval_s)
        await asyncio.to_thread(service.refresh)
        cycles += 1
        if cycles % 60 == 0:
            await asyncio.to_thread(service.garbage_collect, settings.gc_grace_s)


async def _compaction(service: MapTileService, settings: MapTileSettings) -> None:
    """Compact tiles periodically (off unless `compact_interval_s` > 0); a failed run is retried."""
    if settings.compact_interval_s <= 0:
        return
    while True:
        await asyncio.sleep(settings.compact_interval_s)
        try:
            results = await asyncio.to_thread(service.compact, min_new_layers=settings.compact_min_new_layers)
        except Exception:  # the store is unchanged by a failed tile; the next run tries again
            log.exception("tile compaction failed")
            continue
        if results:
            merged = sum(r.merged_traversals for r in results)
            log.info("compacted %d tiles (%d traversal layers merged)", len(results), merged)


async def serve(settings: MapTileSettings, ready: asyncio.Event | None = None) -> None:
    """Run all transports until SIGINT/SIGTERM, then stop them within the grace period."""
    service = await asyncio.to_thread(open_service, settings)
    metrics = Metrics()
    # Flight first: once gRPC health says SERVING, every transport is listening.
    flight_server = await asyncio.to_thread(_start_flight, service, settings, metrics)
    server, grpc_port, health_servicer = await start_grpc_server(service, settings, metrics)
    app = create_app(service, settings, metrics)
    http = uvicorn.Server(
        uvicorn.Config(
            app, host=settings.http_host, port=settings.http_port, log_level="warning", lifespan="off"
        )
    )
    zenoh_adapter = ZenohAdapter(service, settings, metrics) if settings.zenoh_enabled else None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    http_task = asyncio.create_task(http.serve())
    maintenance = asyncio.create_task(_maintenance(service, settings))
    compaction = asyncio.create_task(_compaction(service, settings))
    try:
        if zenoh_adapter is not None:
            await asyncio.to_thread(zenoh_adapter.start)
        while not http.started and not http_task.done():
            await asyncio.sleep(0.01)
        if http_task.done():
            http_task.result()  # re-raise a bind error
        print(
            f"maptile: serving store={settings.store} grpc={settings.grpc_host}:{grpc_port} "
            f"http={settings.http_host}:{settings.http_port} zenoh={'on' if zenoh_adapter else 'off'} "
            f"flight={f'{settings.flight_host}:{flight_server.port}' if flight_server else 'off'} "
            f"traversals={len(service.list_traversals())}",
            flush=True,
        )
        if ready is not None:
            ready.set()
        await stop.wait()
    finally:
        await health_servicer.enter_graceful_shutdown()
        maintenance.cancel()
        compaction.cancel()
        http.should_exit = True
        await server.stop(settings.grace_s)
        if flight_server is not None:
            await asyncio.to_thread(flight_server.shutdown)  # waits for the streams in flight
        with contextlib.suppress(Exception):
            await http_task
        if zenoh_adapter is not None:
            await asyncio.to_thread(zenoh_adapter.close)
        await asyncio.to_thread(service.close)
        print("maptile: stopped", flush=True)


def run(settings: MapTileSettings) -> None:
    """Blocking entry point of `priormap serve maptile`."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(serve(settings))
