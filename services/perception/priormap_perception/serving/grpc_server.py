"""gRPC transport of the perception service: unary `Perceive` and per-vehicle `PerceiveStream`."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import _async as health_aio  # the asyncio servicer (grpc_health's health.aio)
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from priormap.errors import InvalidArgument, PriormapError, ResourceExhausted
from priormap.transport import (
    RefuseUndecodable,
    add_grpc_port,
    grpc_server_options,
    grpc_status,
    require_bearer,
)
from priormap.typing import NDArrayAny
from priormap.v1 import common_pb2, perception_pb2, perception_pb2_grpc
from priormap_perception.serving.service import Answer, PerceptionService, StreamState

SERVICE_NAME = perception_pb2.DESCRIPTOR.services_by_name["PerceptionService"].full_name

status_of = grpc_status


def ndarray(array: NDArrayAny) -> common_pb2.NDArray:
    """An NDArray message (little-endian bytes)."""
    a = np.ascontiguousarray(array)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return common_pb2.NDArray(dtype=a.dtype.name, shape=list(a.shape), data=a.tobytes())


def answer_to_proto(answer: Answer) -> perception_pb2.PerceiveResponse:
    """The response message of one frame."""
    r, p = answer.result, answer.prior
    traversals = (
        sorted({pl.layer.traversal_id for pl in p.patch.layers}) if p.patch is not None and p.used else []
    )
    return perception_pb2.PerceiveResponse(
        vehicle_id=answer.frame.vehicle_id,
        timestamp_ns=answer.frame.timestamp_ns,
        detections=perception_pb2.Detections(
            center_m=ndarray(r.center_m),
            size_lwh_m=ndarray(r.size_lwh_m),
            yaw_rad=ndarray(r.yaw_rad),
            velocity_mps=ndarray(r.velocity_mps),
            score=ndarray(r.score),
            category=list(r.category),
        ),
        map=perception_pb2.MapElements(
            points_m=ndarray(r.polylines_m), score=ndarray(r.polyline_score), label=list(r.polyline_label)
        ),
        prior=perception_pb2.PriorUsage(
            used=p.used,
            status=p.status,
            detail=p.detail,
            point_count=p.patch.point_count if p.patch is not None and p.used else 0,
            traversal_ids=traversals,
        ),
        timing=perception_pb2.Timing(
            prior_ms=p.fetch_s * 1e3,
            queue_ms=answer.queue_s * 1e3,
            model_ms=answer.model_s * 1e3,
            total_ms=answer.total_s * 1e3,
            batch_size=answer.batch_size,
        ),
    )


class PerceptionGrpc(perception_pb2_grpc.PerceptionServiceServicer):
    """Maps RPCs to the service object; errors to status codes naming the field."""

    def __init__(self, service: PerceptionService) -> None:
        self.service = service
        self._token = service.settings.token.get_secret_value()
        self._streams = 0  # open PerceiveStream calls (all on the event loop's thread)

    def _authorize(self, context: grpc.aio.ServicerContext[Any, Any]) -> None:
        given = str(dict(context.invocation_metadata() or ()).get("authorization", ""))
        require_bearer(given, self._token, "inference")

    async def Perceive(  # noqa: N802  (gRPC method names)
        self, request: perception_pb2.PerceiveRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> perception_pb2.PerceiveResponse:
        """One frame without temporal state."""
        try:
            self._authorize(context)
            answer = await self.service.perceive(await self.service.decode(request))
        except PriormapError as exc:
            self.service.metrics.requests.labels("grpc", status_of(exc).name).inc()
            await context.abort(status_of(exc), str(exc))
            raise AssertionError("abort returned") from exc
        self.service.metrics.requests.labels("grpc", "OK").inc()
        return answer_to_proto(answer)

    async def PerceiveStream(  # noqa: N802
        self,
        request_iterator: AsyncIterator[perception_pb2.PerceiveRequest],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> AsyncIterator[perception_pb2.PerceiveResponse]:
        """One vehicle's frames in order; a bad frame gets an error result and the stream goes on."""
        try:
            self._authorize(context)
            self._check_stream_count()
        except PriormapError as exc:
            await context.abort(status_of(exc), str(exc))
        state = StreamState()
        self._streams += 1
        self.service.metrics.streams.inc()
        try:
            async for request in request_iterator:
                try:
                    if state.vehicle_id and request.vehicle_id != state.vehicle_id:
                        raise InvalidArgument("vehicle_id", f"this stream belongs to {state.vehicle_id!r}")
                    frame = await self.service.decode(request)
                    state.vehicle_id = state.vehicle_id or request.vehicle_id
                    answer = await self.service.perceive(frame, state)
                except PriormapError as exc:
                    code = status_of(exc)
                    self.service.metrics.requests.labels("grpc-stream", code.name).inc()
                    yield perception_pb2.PerceiveResponse(
                        vehicle_id=request.vehicle_id,
                        timestamp_ns=request.timestamp_ns,
                        error_code=code.name,
                        error_message=str(exc),
                    )
                    continue
                self.service.metrics.requests.labels("grpc-stream", "OK").inc()
                yield answer_to_proto(answer)
        finally:
            self._streams -= 1
            self.service.metrics.streams.dec()

    def _check_stream_count(self) -> None:
        limit = self.service.settings.max_streams
        if self._streams >= limit:
            raise ResourceExhausted("streams", f"{limit} streams are open, the most this service takes")


async def start_grpc_server(
    service: PerceptionService,
) -> tuple[grpc.aio.Server, int, health_aio.HealthServicer]:
    """Build and start the server (health NOT_SERVING until the caller marks the model ready)."""
    settings = service.settings
    server = grpc.aio.server(
        options=grpc_server_options(settings.max_message_bytes), interceptors=[RefuseUndecodable()]
    )
    perception_pb2_grpc.add_PerceptionServiceServicer_to_server(PerceptionGrpc(service), server)
    health_servicer = health_aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
        server,
    )
    port = add_grpc_port(
        server,
        f"{settings.grpc_host}:{settings.grpc_port}",
        settings.grpc_tls_cert_file,
        settings.grpc_tls_key_file,
        settings.grpc_tls_client_ca_file,
    )
    if port == 0:
        raise OSError(f"cannot bind gRPC on {settings.grpc_host}:{settings.grpc_port}")
    await server.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    return server, port, health_servicer
