"""Perception service process: settings → model → prior source → batching → gRPC, REST and Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from typing import Any

import torch
import uvicorn

from priormap import keys
from priormap.cpus import compute_threads
from priormap.tile_events import accept_tile_event
from priormap.transport import ClientTls
from priormap_perception.model.decode import BoxDecoding
from priormap_perception.serving.grpc_server import SERVICE_NAME, start_grpc_server
from priormap_perception.serving.metrics import Metrics
from priormap_perception.serving.priors import PriorSource
from priormap_perception.serving.rest import create_app
from priormap_perception.serving.runner import ModelRunner
from priormap_perception.serving.service import PerceptionService
from priormap_perception.serving.settings import PerceptionSettings

log = logging.getLogger("priormap.perception")


class TileEventListener:
    """Invalidates cached tiles on the map-tile service's `tile updated` events (one Zenoh session).

    With an event token, only events that the map-tile service signed with it are taken; others are
    counted as rejected and change nothing.
    """

    def __init__(self, priors: PriorSource, settings: PerceptionSettings, metrics: Metrics) -> None:
        self.priors = priors
        self.settings = settings
        self.metrics = metrics
        self._token = settings.event_token.get_secret_value()
        self._session: Any = None

    def start(self) -> None:
        """Open the session and subscribe."""
        import zenoh

        from priormap.transport import zenoh_config

        s = self.settings
        self._session = zenoh.open(
            zenoh_config(
                s.zenoh_mode, s.zenoh_connect, s.zenoh_listen, s.zenoh_multicast_scouting, s.zenoh_config_file
            )
        )
        self._session.declare_subscriber(keys.TILE_EVENTS_ALL, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        payload = sample.payload.to_bytes()
        tile = accept_tile_event(str(sample.key_expr), payload, attachment, self._token)
        if tile is None:
            self.metrics.tile_events.labels("rejected").inc()
            return
        self.metrics.tile_events.labels("accepted").inc()
        self.priors.invalidate(tile)  # cheap: drops one cache entry

    def close(self) -> None:
        """Close the session."""
        if self._session is not None:
            self._session.close()
            self._session = None


def box_decoding(settings: PerceptionSettings) -> BoxDecoding:
    """The service's box decoding, from its `box_*` settings."""
    return BoxDecoding(
        settings.box_quality_power,
        settings.box_nms_radius_m,
        settings.box_nms_size_scale,
        settings.box_max_boxes,
        settings.box_fuse_centers,
        settings.box_vote,
    )


async def serve(settings: PerceptionSettings) -> None:
    """Run until SIGINT/SIGTERM."""
    torch.set_num_threads(compute_threads(settings.threads))
    if not settings.checkpoint:
        from priormap.errors import InvalidArgument

        raise InvalidArgument("checkpoint", "a checkpoint path is required (train one with `priormap train`)")
    runner = await asyncio.to_thread(
        ModelRunner.from_checkpoint, settings.checkpoint, settings.device, box_decoding(settings)
    )
    priors = PriorSource(
        settings.maptile,
        token=settings.maptile_token.get_secret_value(),
        tls=ClientTls(settings.maptile_tls_ca_file) if settings.maptile_tls_ca_file else None,
        timeout_s=settings.maptile_timeout_s,
        retry_s=settings.maptile_retry_s,
        range_m=settings.prior_range_m,
        margin_m=settings.cache_margin_m,
        merged_tiles=settings.merged_tiles,
        merge_voxel_m=settings.prior_merge_voxel_m,
        columns=runner.layout.query_columns,
    )
    metrics = Metrics()
    service = PerceptionService(runner, priors, settings, metrics)
    ready: dict[str, Any] = {"model": False}
    server, port, health = await start_grpc_server(service)
    http = uvicorn.Server(
        uvicorn.Config(
            create_app(service, ready),
            host=settings.http_host,
            port=settings.http_port,
            log_level="warning",
            lifespan="off",
        )
    )
    listener = TileEventListener(priors, settings, metrics) if settings.zenoh_enabled else None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    http_task = asyncio.create_task(http.serve())
    try:
        service.start()
        if listener is not None:
            await asyncio.to_thread(listener.start)
        warm_s = await asyncio.to_thread(runner.warm_up)
        ready["model"] = True
        metrics.ready.set(1)
        from grpc_health.v1 import health_pb2

        for name in ("", SERVICE_NAME):
            await health.set(name, health_pb2.HealthCheckResponse.SERVING)
        while not http.started and not http_task.done():
            await asyncio.sleep(0.01)
        if http_task.done():
            http_task.result()
        print(
            f"perception: serving model={runner.config.name} device={runner.device} "
            f"grpc={settings.grpc_host}:{port} http={settings.http_host}:{settings.http_port} "
            f"maptile={settings.maptile} warm-up={warm_s:.2f}s",
            flush=True,
        )
        await stop.wait()
    finally:
        await health.enter_graceful_shutdown()
        await server.stop(settings.grace_s)
        http.should_exit = True
        with contextlib.suppress(Exception):
            await http_task
        await service.stop()
        if listener is not None:
            await asyncio.to_thread(listener.close)
        priors.close()
        print("perception: stopped", flush=True)


def run(settings: PerceptionSettings) -> None:
    """Blocking entry point of `priormap serve perception`."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(serve(settings))
