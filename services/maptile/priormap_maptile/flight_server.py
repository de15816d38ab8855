"""Arrow Flight transport of the map-tile service: the bulk path for patches, beside gRPC.

`DoGet` with a ticket that is a serialized `PatchRequest` streams the patch that gRPC `GetPatch` would
stream for it, as record batches (`priormap.arrow_patch`): the same query validation, the same token
check (the read token, as a `authorization: Bearer <token>` header) and exactly the same points. Arrow's
C++ gRPC sends the batches' buffers without copying them, where Python gRPC copies every frame; on
loopback that is the difference between the in-process read and a patch over the wire.

Errors travel as Flight errors whose `extra_info` is JSON `{"kind", "field", "message"}`
(`PermissionDenied` as UNAUTHENTICATED, the rest as server errors), never a Python traceback.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any, TypeVar

import pyarrow as pa
from pyarrow import flight

from priormap import arrow_patch, wire
from priormap.errors import InvalidArgument, PermissionDenied, PriormapError
from priormap.retrieval import Patch
from priormap.transport import grpc_status, read_pem, require_bearer
from priormap.v1 import maptile_pb2
from priormap_maptile.metrics import Metrics
from priormap_maptile.service import MapTileService
from priormap_maptile.settings import MapTileSettings

_AUTH = "authorization"
_AHEAD = 2  # record batches cropped ahead of the one being written
T = TypeVar("T")


def flight_error(exc: PriormapError) -> flight.FlightError:
    """The Flight error a priormap error travels as."""
    info = json.dumps({"kind": type(exc).__name__, "field": exc.field, "message": exc.message}).encode()
    if isinstance(exc, PermissionDenied):
        return flight.FlightUnauthenticatedError(str(exc), extra_info=info)
    return flight.FlightServerError(str(exc), extra_info=info)


class _Authorization(flight.ServerMiddleware):  # type: ignore[misc]  # pyarrow is untyped
    """The call's `authorization` header, for the handler's token check."""

    def __init__(self, value: str) -> None:
        self.value = value


class _AuthorizationFactory(flight.ServerMiddlewareFactory):  # type: ignore[misc]
    def start_call(self, info: Any, headers: dict[str, list[Any]]) -> _Authorization:
        values = headers.get(_AUTH) or [""]
        value = values[0]
        return _Authorization(value.decode(errors="replace") if isinstance(value, bytes) else str(value))


class MapTileFlight(flight.FlightServerBase):  # type: ignore[misc]
    """Serves patches by `DoGet`; listening from construction until `shutdown`."""

    def __init__(
        self, service: MapTileService, settings: MapTileSettings, metrics: Metrics, **server: Any
    ) -> None:
        super().__init__(middleware={_AUTH: _AuthorizationFactory()}, **server)
        self.service = service
        self.settings = settings
        self.metrics = metrics
        self._read_token = settings.read_token.get_secret_value()

    def do_get(self, context: flight.ServerCallContext, ticket: flight.Ticket) -> flight.FlightDataStream:
        """The patch of the `PatchRequest` in the ticket."""
        start = time.perf_counter()
        try:
            authorization = context.get_middleware(_AUTH)
            require_bearer(authorization.value if authorization else "", self._read_token, "read")
            schema, batches = self._patch(ticket.ticket)
        except PriormapError as exc:
            self.metrics.requests.labels("flight", "DoGet", grpc_status(exc).name).inc()
            raise flight_error(exc) from exc
        self.metrics.requests.labels("flight", "DoGet", "OK").inc()
        return flight.GeneratorStream(schema, self._counted(context, batches, start))

    def _patch(self, ticket: bytes) -> tuple[pa.Schema, Iterator[pa.RecordBatch]]:
        request = wire.parse_message(maptile_pb2.PatchRequest, ticket, "ticket")
        query = wire.query_from_proto(
            request, default_window_s=self.settings.exclude_window_s, max_range_m=self.settings.max_range_m
        )
        streamed = self.service.stream_patch(query)
        self.metrics.patch_points.inc(streamed.point_count)
        if isinstance(streamed, Patch):
            schema = arrow_patch.patch_schema(wire.patch_header(streamed))
            return schema, arrow_patch.record_batches(schema, streamed.columns)
        schema = arrow_patch.patch_schema(wire.plan_header(streamed))
        return schema, arrow_patch.plan_batches(streamed, schema)

    def _counted(
        self, context: flight.ServerCallContext, batches: Iterator[pa.RecordBatch], start: float
    ) -> Iterator[pa.RecordBatch]:
        sent = 0
        try:
            for batch in _ahead(batches, _AHEAD):
                if context.is_cancelled():
                    return
                sent += batch.nbytes
                yield batch
        except PriormapError as exc:
            raise flight_error(exc) from exc
        self.metrics.patch_bytes.inc(sent)
        self.metrics.latency.labels("flight", "DoGet").observe(time.perf_counter() - start)


def _ahead(items: Iterator[T], depth: int) -> Iterator[T]:
    """The items, produced by a thread up to `depth` ahead of the consumer.

    The next layers are cropped while Arrow writes the previous ones. An exception of the producer is
    raised to the consumer; a consumer that stops early stops the producer.
    """
    ready: queue.Queue[tuple[bool, Any]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(more: bool, item: Any) -> bool:
        while not stop.is_set():
            try:
                ready.put((more, item), timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(True, item):
                    return
        except BaseException as exc:  # handed to the consumer, which raises it
            put(False, exc)
            return
        put(False, None)

    thread = threading.Thread(target=produce, name="flight-patch", daemon=True)
    thread.start()
    try:
        while True:
            more, item = ready.get()
            if not more:
                if item is not None:
                    raise item
                return
            yield item
    finally:
        stop.set()


def flight_location(settings: MapTileSettings) -> str:
    """The URI the Flight server binds (grpc+tls:// when the gRPC server has a certificate)."""
    scheme = "grpc+tls" if settings.grpc_tls_cert_file else "grpc+tcp"
    return f"{scheme}://{settings.flight_host}:{settings.flight_port}"


def start_flight_server(
    service: MapTileService, settings: MapTileSettings, metrics: Metrics
) -> MapTileFlight:
    """Bind and start the Flight server, with the gRPC server's TLS files and client CA when set."""
    options: dict[str, Any] = {"location": flight_location(settings)}
    if settings.grpc_tls_cert_file or settings.grpc_tls_key_file or settings.grpc_tls_client_ca_file:
        if not (settings.grpc_tls_cert_file and settings.grpc_tls_key_file):
            raise InvalidArgument("grpc_tls_cert_file", "TLS needs both a certificate and its private key")
        cert = read_pem(settings.grpc_tls_cert_file, "grpc_tls_cert_file")
        key = read_pem(settings.grpc_tls_key_file, "grpc_tls_key_file")
        options["tls_certificates"] = [flight.CertKeyPair(cert, key)]
        if settings.grpc_tls_client_ca_file:
            options["verify_client"] = True
            options["root_certificates"] = read_pem(
                settings.grpc_tls_client_ca_file, "grpc_tls_client_ca_file"
            )
    return MapTileFlight(service, settings, metrics, **options)
