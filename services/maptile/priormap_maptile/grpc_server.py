"""gRPC transport of the map-tile service: a thin `grpc.aio` adapter over `MapTileService`."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterator, Callable, Iterator
from functools import partial
from typing import Any, TypeVar

import grpc
from google.protobuf import message_factory
from grpc_health.v1 import _async as health_aio  # the asyncio servicer (grpc_health's health.aio)
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from priormap import frames, wire, wire_changes
from priormap.errors import FailedPrecondition, InvalidArgument, PriormapError
from priormap.mapformat import TileKey, validate_city
from priormap.retrieval import Patch
from priormap.transport import (
    RefuseUndecodable,
    add_grpc_port,
    grpc_server_options,
    grpc_status,
    require_bearer,
)
from priormap.v1 import maptile_pb2, maptile_pb2_grpc
from priormap_maptile.metrics import Metrics
from priormap_maptile.service import MapTileService, check_cached_count
from priormap_maptile.settings import MapTileSettings
from priormap_maptile.uploads import LayerUpload

SERVICE_NAME = maptile_pb2.DESCRIPTOR.services_by_name["MapTileService"].full_name
# Frames a patch stream encodes ahead of the one on the wire (two batches of this many bytes at most).
_PREFETCH_BYTES = 16 << 20
MESSAGE_HEADROOM_BYTES = 4096  # a response's framing beside its payload

T = TypeVar("T")


class MapTileGrpc(maptile_pb2_grpc.MapTileServiceServicer):
    """Maps RPCs to service calls, errors to status codes, and checks tokens and deadlines."""

    def __init__(self, service: MapTileService, settings: MapTileSettings, metrics: Metrics) -> None:
        self.service = service
        self.settings = settings
        self.metrics = metrics
        self._write_token = settings.write_token.get_secret_value()
        self._read_token = settings.read_token.get_secret_value()

    # ------------------------------------------------------------- plumbing

    def _authorize(self, context: grpc.aio.ServicerContext[Any, Any], write: bool) -> None:
        wanted = self._write_token if write else self._read_token
        if not wanted:
            return
        metadata = dict(context.invocation_metadata() or ())
        require_bearer(str(metadata.get("authorization", "")), wanted, "write" if write else "read")

    async def _abort(
        self, context: grpc.aio.ServicerContext[Any, Any], method: str, exc: PriormapError
    ) -> None:
        code = grpc_status(exc)
        self.metrics.requests.labels("grpc", method, code.name).inc()
        await context.abort(code, str(exc))

    @staticmethod
    def _check_deadline(context: grpc.aio.ServicerContext[Any, Any]) -> None:
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0:
            raise asyncio.CancelledError

    async def _call(
        self, context: grpc.aio.ServicerContext[Any, Any], method: str, write: bool, fn: Callable[[], T]
    ) -> T:
        start = time.perf_counter()
        try:
            self._authorize(context, write)
            result = await asyncio.to_thread(fn)
        except PriormapError as exc:
            await self._abort(context, method, exc)
            raise AssertionError("abort returned") from exc
        self.metrics.requests.labels("grpc", method, "OK").inc()
        self.metrics.latency.labels("grpc", method).observe(time.perf_counter() - start)
        return result

    # ------------------------------------------------------------ retrieval

    async def GetPatch(  # type: ignore[override]  # noqa: N802  (frames are pre-encoded PatchChunks, see add_servicer)
        self, request: maptile_pb2.PatchRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> AsyncIterator[bytes]:
        """Stream a patch: header, then column chunks (pre-encoded PatchChunk frames)."""
        start = time.perf_counter()

        def frames() -> Any:
            query = wire.query_from_proto(
                request,
                default_window_s=self.settings.exclude_window_s,
                max_range_m=self.settings.max_range_m,
            )
            streamed = self.service.stream_patch(query)
            self.metrics.patch_points.inc(streamed.point_count)
            if isinstance(streamed, Patch):
                return wire.patch_frames(streamed, self.settings.chunk_bytes)
            return wire.plan_frames(streamed, self.settings.chunk_bytes)

        stream = await self._call(context, "GetPatch", False, frames)
        sent = 0
        async for frame in _prefetched(stream, max(1, _PREFETCH_BYTES // self.settings.chunk_bytes)):
            self._check_deadline(context)
            sent += len(frame)
            yield frame
        self.metrics.patch_bytes.inc(sent)
        self.metrics.latency.labels("grpc", "GetPatch.stream").observe(time.perf_counter() - start)

    async def GetTiles(  # type: ignore[override]  # noqa: N802  (pre-encoded TilesChunks)
        self, request: maptile_pb2.TilesRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> AsyncIterator[bytes]:
        """Differential tile fetch (pre-encoded TilesChunk frames)."""

        def run() -> Any:
            pose = wire.se3_from_proto(request.city_T_ego, "city_T_ego")
            check_cached_count(len(request.cached))
            cached: dict[TileKey, str] = {}
            for item in request.cached:
                cached[wire.tile_from_proto(item.key)] = item.version
            return self.service.get_tiles(
                request.city, pose, float(request.range_m), cached, tuple(request.columns), request.merged
            )

        diff = await self._call(context, "GetTiles", False, run)
        header = maptile_pb2.TilesHeader(
            tiles=[
                maptile_pb2.TileInfo(
                    key=wire.tile_to_proto(t.key),
                    version=t.version,
                    layers=[wire.layer_info_to_proto(layer) for layer, _ in t.layers],
                    covered=[wire.layer_info_to_proto(layer) for layer in t.covered],
                    merged_voxel_m=t.voxel_m,
                    contradicted_by=[wire.layer_info_to_proto(r) for r in t.contradicted_by],
                )
                for t in diff.tiles
            ],
            remove=[wire.tile_to_proto(k) for k in diff.remove],
            unchanged=[wire.tile_to_proto(k) for k in diff.unchanged],
        )
        first_cols = next((cols for t in diff.tiles for _, cols in t.layers), None)
        if first_cols is not None:
            header.columns.extend(frames.column_spec(n, first_cols[n]) for n in diff.columns)
        yield maptile_pb2.TilesChunk(header=header).SerializeToString()
        for tile in diff.tiles:
            for layer, cols in tile.layers:
                self._check_deadline(context)
                for frame in frames.iter_column_frames(
                    frames.TILES_DATA_FIELD,
                    {n: cols[n] for n in diff.columns},
                    {},
                    layer.layer_id,
                    self.settings.chunk_bytes,
                ):
                    yield frame

    # --------------------------------------------------------------- writes

    async def BeginTraversal(  # noqa: N802
        self, request: maptile_pb2.BeginTraversalRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.BeginTraversalResponse:
        """Open a write session."""
        session_id = await self._call(
            context,
            "BeginTraversal",
            True,
            lambda: self.service.begin_traversal(wire.meta_from_proto(request.meta)),
        )
        return maptile_pb2.BeginTraversalResponse(session_id=session_id)

    async def PutLayer(  # noqa: N802
        self,
        request_iterator: AsyncIterator[maptile_pb2.PutLayerChunk],
        context: grpc.aio.ServicerContext[Any, Any],
    ) -> maptile_pb2.PutLayerResponse:
        """Receive one layer (header, then every byte of every column), then write it.

        However the stream ends without an answer (an error, a cancel, a message over the size
        limit that grpc ends the call for without waking this handler), the upload is cancelled,
        so the session is as if the layer had never started and a retry of the tile works.
        """
        start = time.perf_counter()
        upload = None
        try:
            self._authorize(context, True)
            upload = await self._open_upload(request_iterator)
            # grpc-stubs declares the callback as a class; grpc takes any callable of the context
            context.add_done_callback(partial(self._settle_upload, upload))  # type: ignore[arg-type]
            async for message in request_iterator:
                if message.WhichOneof("part") != "data":
                    raise InvalidArgument("header", "a second LayerHeader in one PutLayer stream")
                upload.write(message.data.column, int(message.data.byte_offset), message.data.data)
            record = await asyncio.to_thread(self.service.finish_layer, upload)
        except PriormapError as exc:
            if upload is not None:
                self.service.cancel_layer(upload)
            await self._abort(context, "PutLayer", exc)
            raise AssertionError("abort returned") from exc
        except BaseException:
            if upload is not None:
                self.service.cancel_layer(upload)
            raise
        upload.answered = True
        self.metrics.requests.labels("grpc", "PutLayer", "OK").inc()
        self.metrics.latency.labels("grpc", "PutLayer").observe(time.perf_counter() - start)
        return maptile_pb2.PutLayerResponse(layer_id=record.layer_id, point_count=record.point_count)

    async def _open_upload(self, request_iterator: AsyncIterator[maptile_pb2.PutLayerChunk]) -> LayerUpload:
        """Read the stream's LayerHeader and open the upload it declares."""
        first = await anext(aiter(request_iterator), None)
        if first is None or first.WhichOneof("part") != "header":
            raise InvalidArgument("header", "a PutLayer stream starts with a LayerHeader")
        header = first.header
        return self.service.open_layer(
            header.session_id,
            wire.tile_from_proto(header.tile),
            int(header.point_count),
            {c.name: (c.dtype, c.width) for c in header.columns},
        )

    def _settle_upload(self, upload: LayerUpload, context: grpc.aio.ServicerContext[Any, Any]) -> None:
        """When the call is over: an upload whose writer did not get its answer is cancelled."""
        if not upload.answered or context.cancelled():
            self.service.cancel_layer(upload)

    async def CommitTraversal(  # noqa: N802
        self, request: maptile_pb2.CommitTraversalRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.TraversalInfo:
        """Make the session's layers visible, with the map changes the traversal found."""

        def run() -> Any:
            changes = wire_changes.changes_from_request(request)  # InvalidArgument before any write
            return self.service.commit_traversal(request.session_id, list(request.layer_ids), changes)

        manifest = await self._call(context, "CommitTraversal", True, run)
        return wire.manifest_to_proto(manifest)

    async def AbortTraversal(  # noqa: N802
        self, request: maptile_pb2.AbortTraversalRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.AbortTraversalResponse:
        """Drop a write session."""
        await self._call(
            context, "AbortTraversal", True, lambda: self.service.abort_traversal(request.session_id)
        )
        return maptile_pb2.AbortTraversalResponse()

    async def DeleteTraversal(  # noqa: N802
        self, request: maptile_pb2.DeleteTraversalRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.DeleteTraversalResponse:
        """Remove a traversal from the map."""
        tiles = await self._call(
            context, "DeleteTraversal", True, lambda: self.service.delete_traversal(request.traversal_id)
        )
        return maptile_pb2.DeleteTraversalResponse(tiles=[wire.tile_to_proto(t) for t in tiles])

    # -------------------------------------------------------------- catalog

    async def ListTraversals(  # noqa: N802
        self, request: maptile_pb2.ListTraversalsRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.ListTraversalsResponse:
        """The traversal catalog."""
        manifests = await self._call(
            context, "ListTraversals", False, lambda: self.service.list_traversals(request.city)
        )
        return maptile_pb2.ListTraversalsResponse(traversals=[wire.manifest_to_proto(m) for m in manifests])

    async def ListChanges(  # noqa: N802
        self, request: maptile_pb2.ListChangesRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.ListChangesResponse:
        """The change records committed for some tiles (what a builder's new drive judges)."""

        def run() -> maptile_pb2.ListChangesResponse:
            city = validate_city(request.city, "city")
            tiles = [wire.tile_from_proto(t) for t in request.tiles]
            docs = self.service.change_records(city, tiles, int(request.before_ns))
            response = maptile_pb2.ListChangesResponse(
                records=[wire_changes.record_to_proto(doc, tiles) for doc in docs]
            )
            size, limit = response.ByteSize(), self.settings.max_message_bytes - MESSAGE_HEADROOM_BYTES
            if size > limit:
                raise FailedPrecondition(
                    "tiles",
                    f"their change records take {size} bytes, more than one message ({limit}); ask for fewer",
                )
            return response

        return await self._call(context, "ListChanges", False, run)

    async def GetCoverage(  # noqa: N802
        self, request: maptile_pb2.CoverageRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.CoverageResponse:
        """Traversals per tile."""
        rows = await self._call(context, "GetCoverage", False, lambda: self.service.coverage(request.city))
        return maptile_pb2.CoverageResponse(
            tiles=[
                maptile_pb2.TileCoverage(
                    key=wire.tile_to_proto(r.key),
                    traversal_count=r.traversal_count,
                    point_count=r.point_count,
                    version=r.version,
                    change_score=r.change_score,
                    last_changed_ns=r.last_changed_ns,
                )
                for r in rows
            ]
        )

    async def GetMapInfo(  # noqa: N802
        self, request: maptile_pb2.MapInfoRequest, context: grpc.aio.ServicerContext[Any, Any]
    ) -> maptile_pb2.MapInfo:
        """Map-level facts."""
        from priormap.mapformat import FORMAT_VERSION, TILE_SIZE_M

        def run() -> maptile_pb2.MapInfo:
            return maptile_pb2.MapInfo(
                cities=self.service.cities_served(),
                traversal_count=len(self.service.list_traversals()),
                layer_count=self.service.layer_count(),
                format_version=FORMAT_VERSION,
                tile_size_m=TILE_SIZE_M,
                descriptor_dim=self.service.descriptor_dim,
            )

        return await self._call(context, "GetMapInfo", False, run)


def _take(iterator: Iterator[bytes], n: int) -> list[bytes]:
    return list(itertools.islice(iterator, n))


async def _prefetched(frames: Iterator[bytes], batch: int) -> AsyncIterator[bytes]:
    """The frames, encoded in a worker thread one batch ahead of those the loop is sending.

    Cropping the next layers overlaps with gRPC writing the previous ones; at most two batches are
    held. A stream that ends early (cancelled, deadline) drops the batch in progress.
    """
    pending = asyncio.ensure_future(asyncio.to_thread(_take, frames, batch))
    try:
        while True:
            ready = await pending
            if not ready:
                return
            pending = asyncio.ensure_future(asyncio.to_thread(_take, frames, batch))
            for frame in ready:
                yield frame
    finally:
        pending.cancel()


def _serialize(message: Any) -> bytes:
    """Response serializer that also passes pre-encoded frames through unchanged."""
    if isinstance(message, bytes | bytearray):
        return bytes(message)
    data: bytes = message.SerializeToString()
    return data


def add_servicer(servicer: MapTileGrpc, server: grpc.aio.Server) -> None:
    """Register every method of the service, like the generated helper, but with `_serialize`.

    Streams of large patches send frames encoded by `priormap.wire` (one payload copy instead of
    protobuf's two); the bytes on the wire are the same PatchChunk/TilesChunk messages.
    """
    descriptor = maptile_pb2.DESCRIPTOR.services_by_name["MapTileService"]
    handlers = {}
    for method in descriptor.methods:
        request_type = message_factory.GetMessageClass(method.input_type)
        behaviour = getattr(servicer, method.name)
        kind = {
            (False, False): grpc.unary_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler,
        }[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = kind(
            behaviour, request_deserializer=request_type.FromString, response_serializer=_serialize
        )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(descriptor.full_name, handlers),))
    # grpc-stubs predates registered handlers (grpcio >= 1.63)
    server.add_registered_method_handlers(descriptor.full_name, handlers)  # type: ignore[attr-defined]


async def start_grpc_server(
    service: MapTileService, settings: MapTileSettings, metrics: Metrics
) -> tuple[grpc.aio.Server, int, health_aio.HealthServicer]:
    """Build and start the server; returns it with the bound port and its health servicer."""
    server = grpc.aio.server(
        options=grpc_server_options(settings.max_message_bytes), interceptors=[RefuseUndecodable()]
    )
    add_servicer(MapTileGrpc(service, settings, metrics), server)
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
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return server, port, health_servicer
