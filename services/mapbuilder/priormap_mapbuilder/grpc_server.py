"""gRPC transport of the map builder: a thin `grpc.aio` adapter over `MapBuilderService`."""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import math
from collections.abc import Callable
from typing import Any, TypeVar

import grpc
from grpc_health.v1 import _async as health_aio  # the asyncio servicer (grpc_health.v1.health.aio)
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from priormap.errors import FailedPrecondition, PermissionDenied, PriormapError
from priormap.transport import RefuseUndecodable, add_grpc_port, grpc_status
from priormap.v1 import mapbuilder_pb2, mapbuilder_pb2_grpc
from priormap_mapbuilder.jobs import JobRecord, QueueUnavailable
from priormap_mapbuilder.worker import MapBuilderService

log = logging.getLogger("priormap.mapbuilder")
SERVICE_NAME = mapbuilder_pb2.DESCRIPTOR.services_by_name["MapBuilderService"].full_name
T = TypeVar("T")

STATE_TO_PROTO = {
    "pending": mapbuilder_pb2.JOB_STATE_PENDING,
    "running": mapbuilder_pb2.JOB_STATE_RUNNING,
    "succeeded": mapbuilder_pb2.JOB_STATE_SUCCEEDED,
    "failed": mapbuilder_pb2.JOB_STATE_FAILED,
    "cancelled": mapbuilder_pb2.JOB_STATE_CANCELLED,
}
PROTO_TO_STATE = {v: k for k, v in STATE_TO_PROTO.items()}


def options_from_proto(options: mapbuilder_pb2.IngestOptions) -> dict[str, Any]:
    """Request options as a dict; unset fields are left out (the worker's defaults apply)."""
    out: dict[str, Any] = {
        "reconstruction": options.reconstruction,
        "features": options.features,
        "cameras": list(options.cameras),
        "frames_per_chunk": options.frames_per_chunk,
        "frame_stride": options.frame_stride,
        "max_frames": options.max_frames,
        "oracle_noise_rel": options.oracle_noise_rel,
        "pca_version": options.pca_version,
    }
    return {k: v for k, v in out.items() if v not in ("", 0, 0.0, [])}


def job_to_proto(record: JobRecord) -> mapbuilder_pb2.Job:
    """The wire form of a job record."""
    opts = record.options
    counts = record.result.get("counts", {}) if record.result else {}
    lidar = counts.get("lidar_median_abs_rel")
    return mapbuilder_pb2.Job(
        job_id=record.job_id,
        state=STATE_TO_PROTO[record.state],
        log_dir=record.log_dir,
        options=mapbuilder_pb2.IngestOptions(
            reconstruction=opts.get("reconstruction", ""),
            features=opts.get("features", ""),
            cameras=list(opts.get("cameras", [])),
            frames_per_chunk=int(opts.get("frames_per_chunk", 0)),
            frame_stride=int(opts.get("frame_stride", 0)),
            max_frames=int(opts.get("max_frames", 0)),
            oracle_noise_rel=float(opts.get("oracle_noise_rel", 0.0)),
            pca_version=opts.get("pca_version", ""),
        ),
        attempts=record.attempts,
        submitted_time_ns=record.submitted_time_ns,
        started_time_ns=record.started_time_ns,
        finished_time_ns=record.finished_time_ns,
        worker_id=record.worker_id,
        chunks_done=record.chunks_done,
        chunks_total=record.chunks_total,
        error_field=record.error_field,
        error_message=record.error_message,
        traversal_id=str(record.result.get("traversal_id", "")) if record.result else "",
        counts=mapbuilder_pb2.StageCounts(
            points_in=int(counts.get("points_in", 0)),
            kept_confidence=int(counts.get("kept_confidence", 0)),
            kept_consistent=int(counts.get("kept_consistent", 0)),
            kept_range=int(counts.get("kept_range", 0)),
            kept_dynamic=int(counts.get("kept_dynamic", 0)),
            voxels_out=int(counts.get("voxels_out", 0)),
            layers=int(counts.get("layers", 0)),
            chunks=int(counts.get("chunks", 0)),
            lidar_points=int(counts.get("lidar_points", 0)),
            lidar_median_abs_rel=math.nan if lidar is None else float(lidar),
        ),
        result_json=json.dumps(record.result) if record.result else "",
    )


class MapBuilderGrpc(mapbuilder_pb2_grpc.MapBuilderServiceServicer):
    """Maps RPCs to service calls and errors to status codes naming the field; checks tokens."""

    def __init__(self, service: MapBuilderService) -> None:
        self.service = service
        self._submit_token = service.settings.submit_token.get_secret_value()
        self._read_token = service.settings.read_token.get_secret_value()

    async def _call(self, context: grpc.aio.ServicerContext[Any, Any], write: bool, fn: Callable[[], T]) -> T:
        try:
            wanted = self._submit_token if write else self._read_token
            if wanted:
                given = str(dict(context.invocation_metadata() or ()).get("authorization", ""))
                if not hmac.compare_digest(given.encode(), f"Bearer {wanted}".encode()):
                    raise PermissionDenied("authorization", "a valid token is required")
            return await asyncio.to_thread(fn)
        except PriormapError as exc:
            code = grpc.StatusCode.UNAVAILABLE if isinstance(exc, QueueUnavailable) else grpc_status(exc)
            await context.abort(code, str(exc))
            raise AssertionError("abort returned") from exc

    async def SubmitTraversal(  # noqa: N802  (gRPC method names)
        self, request: mapbuilder_pb2.SubmitTraversalRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> mapbuilder_pb2.Job:
        """Queue a drive."""
        record = await self._call(
            context, True, lambda: self.service.submit(request.log_dir, options_from_proto(request.options))
        )
        return job_to_proto(record)

    async def GetJob(  # noqa: N802
        self, request: mapbuilder_pb2.GetJobRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> mapbuilder_pb2.Job:
        """One job."""
        return job_to_proto(await self._call(context, False, lambda: self.service.get(request.job_id)))

    async def ListJobs(  # noqa: N802
        self, request: mapbuilder_pb2.ListJobsRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> mapbuilder_pb2.ListJobsResponse:
        """Jobs, optionally of one state."""
        state = PROTO_TO_STATE.get(request.state, "")
        records = await self._call(context, False, lambda: self.service.list_jobs(state))
        return mapbuilder_pb2.ListJobsResponse(jobs=[job_to_proto(r) for r in records])

    async def CancelJob(  # noqa: N802
        self, request: mapbuilder_pb2.CancelJobRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> mapbuilder_pb2.Job:
        """Cancel a job."""
        return job_to_proto(await self._call(context, True, lambda: self.service.cancel(request.job_id)))


async def start_grpc_server(
    service: MapBuilderService,
) -> tuple[grpc.aio.Server, int, health_aio.HealthServicer]:
    """Start the server with health (SERVING) and reflection; returns it, the bound port and health."""
    settings = service.settings
    server = grpc.aio.server(interceptors=[RefuseUndecodable()])
    mapbuilder_pb2_grpc.add_MapBuilderServiceServicer_to_server(MapBuilderGrpc(service), server)
    health_servicer = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, reflection.SERVICE_NAME, health.SERVICE_NAME), server)
    port = add_grpc_port(
        server,
        f"{settings.grpc_host}:{settings.grpc_port}",
        settings.grpc_tls_cert_file,
        settings.grpc_tls_key_file,
        settings.grpc_tls_client_ca_file,
    )
    if port == 0:
        raise FailedPrecondition("grpc_port", f"cannot bind {settings.grpc_host}:{settings.grpc_port}")
    await server.start()
    await set_health(health_servicer, serving=True)
    return server, port, health_servicer


async def set_health(health_servicer: health_aio.HealthServicer, serving: bool) -> None:
    """SERVING or NOT_SERVING, for the server as a whole and for the map-builder service."""
    status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)


async def follow_health(
    health_servicer: health_aio.HealthServicer,
    alive: Callable[[], bool],
    stop: asyncio.Event,
    interval_s: float,
) -> None:
    """Until `stop`: NOT_SERVING while `alive()` is false (a thread that must run has died)."""
    serving = True
    while not stop.is_set():
        now = alive()
        if now != serving:
            if not now:
                log.error("a worker or submission thread has stopped: health is NOT_SERVING")
            await set_health(health_servicer, serving=now)
            serving = now
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), interval_s)
