"""Map-builder worker process: settings → job queue (NATS) → service object → gRPC and Zenoh → worker loop."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading

from priormap_mapbuilder.grpc_server import follow_health, start_grpc_server
from priormap_mapbuilder.nats_queue import JobQueue
from priormap_mapbuilder.settings import MapBuilderSettings
from priormap_mapbuilder.threads import configure_threads
from priormap_mapbuilder.worker import MapBuilderService, queue_config
from priormap_mapbuilder.zenoh_adapter import ZenohAdapter

log = logging.getLogger("priormap.mapbuilder")


async def serve(settings: MapBuilderSettings) -> None:
    """Run the transports and the worker loop until SIGINT/SIGTERM; a running job is handed back."""
    queue = await asyncio.to_thread(JobQueue(queue_config(settings)).connect)
    service = MapBuilderService(settings, queue)
    zenoh_adapter = ZenohAdapter(service) if settings.zenoh_enabled else None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    server = None
    watch: asyncio.Task[None] | None = None
    worker = threading.Thread(target=service.run_forever, name="mapbuilder-worker", daemon=True)

    def alive() -> bool:
        working = worker.is_alive() or not settings.worker_enabled
        return working and (zenoh_adapter is None or zenoh_adapter.alive)

    try:
        if zenoh_adapter is not None:
            await asyncio.to_thread(zenoh_adapter.start)
        port = 0
        if settings.worker_enabled:
            worker.start()
        if settings.grpc_enabled:
            server, port, health = await start_grpc_server(service)
            watch = asyncio.create_task(follow_health(health, alive, stop, settings.health_check_interval_s))
        print(
            f"mapbuilder: worker={service.worker_id if settings.worker_enabled else 'off'} "
            f"queue={settings.nats_url} "
            f"grpc={settings.grpc_host}:{port} "
            f"zenoh={'on' if zenoh_adapter else 'off'} maptile={settings.maptile_target}",
            flush=True,
        )
        await stop.wait()
    finally:
        stop.set()
        if watch is not None:
            await watch
        service.stop()
        if worker.is_alive():
            await asyncio.to_thread(worker.join)
        if server is not None:
            await server.stop(settings.grace_s)
        if zenoh_adapter is not None:
            zenoh_adapter.close()
        await asyncio.to_thread(service.close)


def run(settings: MapBuilderSettings) -> None:
    """Blocking entry point of `priormap serve mapbuilder`."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    log.info("compute threads: %d", configure_threads(settings.threads))
    asyncio.run(serve(settings))


if __name__ == "__main__":  # `python -m priormap_mapbuilder.main`: settings from PRIORMAP_MAPBUILDER_* only
    from priormap_mapbuilder.settings import load_settings

    run(load_settings())
