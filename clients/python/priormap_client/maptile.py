"""Vehicle-side client of the map-tile service: patches, a tile cache, differential updates, writes.

Needs only the base install (grpcio, protobuf, numpy): no torch, no zarr.
"""

from __future__ import annotations

import contextlib
import random
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import grpc

from priormap import frames, wire, wire_changes
from priormap.changes import TraversalChanges
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, PermissionDenied, PriormapError
from priormap.geometry import SE3
from priormap.mapformat import LayerPoints, LayerRecord, TileKey, TraversalMeta
from priormap.retrieval import (
    MergedTile,
    Patch,
    PatchQuery,
    assemble_patch,
    is_excluded,
    select_layers,
    tiles_in_range,
)
from priormap.row_bands import band_starts, is_stored_order
from priormap.transport import ClientTls, grpc_channel
from priormap.typing import NDArrayAny
from priormap.v1 import maptile_pb2, maptile_pb2_grpc
from priormap_client.errors import ServiceUnavailable

T = TypeVar("T")

_SERVICE = maptile_pb2.DESCRIPTOR.services_by_name["MapTileService"].full_name

_RETRYABLE = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED}
_ERRORS: dict[grpc.StatusCode, type[PriormapError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.UNAUTHENTICATED: PermissionDenied,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
}


def channel_options(max_message_bytes: int) -> list[tuple[str, Any]]:
    """Client channel arguments matching the server's limits and keepalive."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
    ]


def translate(error: grpc.RpcError) -> Exception:
    """A priormap error for a status the caller can act on; ServiceUnavailable otherwise."""
    code = error.code()
    details = error.details() or ""
    kind = _ERRORS.get(code)
    if kind is not None:
        field, _, message = details.partition(": ")
        return kind(field, message or details)
    return ServiceUnavailable(code.name, details)


class MapTileClient:
    """Typed gRPC client with deadlines and retries of idempotent reads (TLS when `tls` is given)."""

    def __init__(
        self,
        target: str,
        *,
        token: str = "",
        timeout_s: float = 30.0,
        retries: int = 3,
        max_message_bytes: int = 64 << 20,
        tls: ClientTls | None = None,
    ) -> None:
        self.target = target
        self.timeout_s = timeout_s
        self.retries = retries
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = grpc_channel(target, channel_options(max_message_bytes), tls)
        self._stub = maptile_pb2_grpc.MapTileServiceStub(self._channel)
        # The bulk streams as serialized frames: `priormap.wire` reads payloads as views of them and
        # copies each once into its column, where protobuf's message objects would copy it twice more.
        self._patch_frames = self._channel.unary_stream(
            f"/{_SERVICE}/GetPatch",
            request_serializer=maptile_pb2.PatchRequest.SerializeToString,
            response_deserializer=None,
        )
        self._tile_frames = self._channel.unary_stream(
            f"/{_SERVICE}/GetTiles",
            request_serializer=maptile_pb2.TilesRequest.SerializeToString,
            response_deserializer=None,
        )

    def close(self) -> None:
        """Close the channel."""
        self._channel.close()

    def __enter__(self) -> MapTileClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _retry(self, call: Callable[[float], T], timeout_s: float | None) -> T:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        attempt = 0
        while True:
            try:
                return call(max(0.001, deadline - time.monotonic()))
            except grpc.RpcError as exc:
                attempt += 1
                retry = exc.code() in _RETRYABLE and attempt <= self.retries
                pause = min(2.0, 0.1 * 2**attempt) * (0.5 + random.random())
                if not retry or time.monotonic() + pause >= deadline:
                    raise translate(exc) from exc
                time.sleep(pause)

    # ------------------------------------------------------------------ reads

    def get_patch(self, query: PatchQuery, timeout_s: float | None = None) -> Patch:
        """The patch of `query`, assembled from the streamed chunks."""
        request = wire.query_to_proto(query)
        return self._retry(
            lambda t: wire.patch_from_frames(self._patch_frames(request, timeout=t, metadata=self._metadata)),
            timeout_s,
        )

    def list_traversals(
        self, city: str = "", timeout_s: float | None = None
    ) -> list[maptile_pb2.TraversalInfo]:
        """The traversal catalog."""
        request = maptile_pb2.ListTraversalsRequest(city=city)
        response = self._retry(
            lambda t: self._stub.ListTraversals(request, timeout=t, metadata=self._metadata), timeout_s
        )
        return list(response.traversals)

    def list_changes(
        self, city: str, tiles: Sequence[TileKey], before_ns: int = 0, timeout_s: float | None = None
    ) -> list[TraversalChanges]:
        """The committed change records of `tiles`, each cut to those tiles, oldest first.

        Only records observed before `before_ns` are listed (0: any time).
        """
        request = maptile_pb2.ListChangesRequest(
            city=city, tiles=[wire.tile_to_proto(t) for t in tiles], before_ns=before_ns
        )
        response = self._retry(
            lambda t: self._stub.ListChanges(request, timeout=t, metadata=self._metadata), timeout_s
        )
        return [wire_changes.record_from_proto(r, f"records[{i}]") for i, r in enumerate(response.records)]

    def coverage(self, city: str, timeout_s: float | None = None) -> list[maptile_pb2.TileCoverage]:
        """Traversals per tile of a city."""
        request = maptile_pb2.CoverageRequest(city=city)
        response = self._retry(
            lambda t: self._stub.GetCoverage(request, timeout=t, metadata=self._metadata), timeout_s
        )
        return list(response.tiles)

    def map_info(self, timeout_s: float | None = None) -> maptile_pb2.MapInfo:
        """Map-level facts."""
        request = maptile_pb2.MapInfoRequest()
        return self._retry(
            lambda t: self._stub.GetMapInfo(request, timeout=t, metadata=self._metadata), timeout_s
        )

    def get_tiles(
        self,
        city: str,
        city_T_ego: SE3,
        range_m: float,
        cached: Mapping[TileKey, str],
        columns: Sequence[str] = (),
        timeout_s: float | None = None,
        merged: bool = False,
    ) -> tuple[maptile_pb2.TilesHeader, dict[str, dict[str, NDArrayAny]]]:
        """Differential fetch: the header and the columns of every layer of new or changed tiles.

        With `merged`, a compacted tile comes as its merged layer and the layers it does not cover.
        """
        request = maptile_pb2.TilesRequest(
            city=city,
            city_T_ego=wire.se3_to_proto(city_T_ego),
            range_m=range_m,
            cached=[maptile_pb2.CachedTile(key=wire.tile_to_proto(k), version=v) for k, v in cached.items()],
            columns=list(columns),
            merged=merged,
        )

        def call(t: float) -> tuple[maptile_pb2.TilesHeader, dict[str, dict[str, NDArrayAny]]]:
            stream = iter(self._tile_frames(request, timeout=t, metadata=self._metadata))
            frame = next(stream, None)
            first = (
                None if frame is None else frames.parse_frame(maptile_pb2.TilesChunk, frame, "tiles stream")
            )
            if first is None or first.WhichOneof("part") != "header":
                raise FailedPrecondition("stream", "tiles stream did not start with a header")
            layers = wire.layers_from_tile_stream(first.header, wire.tile_chunks_of_frames(stream))
            return first.header, layers

        return self._retry(call, timeout_s)

    # ----------------------------------------------------------------- writes

    def begin_traversal(self, meta: TraversalMeta, timeout_s: float | None = None) -> str:
        """Open a write session."""
        request = maptile_pb2.BeginTraversalRequest(meta=wire.meta_to_proto(meta))
        response = self._retry(
            lambda t: self._stub.BeginTraversal(request, timeout=t, metadata=self._metadata), timeout_s
        )
        return response.session_id

    def put_layer(
        self, session_id: str, tile: TileKey, points: LayerPoints, timeout_s: float | None = None
    ) -> str:
        """Stream one layer; returns its id."""
        try:
            response = self._stub.PutLayer(
                wire.put_layer_chunks(session_id, tile, points),
                timeout=timeout_s or self.timeout_s,
                metadata=self._metadata,
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc
        return response.layer_id

    def commit_traversal(
        self,
        session_id: str,
        layer_ids: Sequence[str],
        timeout_s: float | None = None,
        changes: TraversalChanges | None = None,
    ) -> maptile_pb2.TraversalInfo:
        """Make the session's layers visible at once, with the map changes the traversal found.

        The service refuses (InvalidArgument, nothing committed) changes of another traversal or
        start time than the session's, or a malformed tile change.
        """
        request = maptile_pb2.CommitTraversalRequest(session_id=session_id, layer_ids=list(layer_ids))
        if changes is not None:
            wire_changes.changes_to_request(request, changes)
        try:
            return self._stub.CommitTraversal(
                request, timeout=timeout_s or self.timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def abort_traversal(self, session_id: str) -> None:
        """Drop a write session."""
        try:
            self._stub.AbortTraversal(
                maptile_pb2.AbortTraversalRequest(session_id=session_id),
                timeout=self.timeout_s,
                metadata=self._metadata,
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def delete_traversal(self, traversal_id: str) -> list[TileKey]:
        """Remove a traversal; returns the tiles it covered."""
        try:
            response = self._stub.DeleteTraversal(
                maptile_pb2.DeleteTraversalRequest(traversal_id=traversal_id),
                timeout=self.timeout_s,
                metadata=self._metadata,
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc
        return [wire.tile_from_proto(t) for t in response.tiles]

    def ingest_traversal(
        self,
        meta: TraversalMeta,
        layers: Mapping[TileKey, LayerPoints],
        changes: TraversalChanges | None = None,
    ) -> maptile_pb2.TraversalInfo:
        """Write and commit a whole traversal (with its changes); aborts the session if any step fails."""
        session = self.begin_traversal(meta)
        try:
            ids = [self.put_layer(session, tile, points) for tile, points in layers.items()]
            return self.commit_traversal(session, ids, changes=changes)
        except BaseException:
            with contextlib.suppress(Exception):  # the server expires abandoned sessions anyway
                self.abort_traversal(session)
            raise


@dataclass
class CacheStats:
    """What one differential update did."""

    received_tiles: int
    removed_tiles: int
    unchanged_tiles: int
    received_bytes: int


def with_bands(record: LayerRecord, xyz_city: NDArrayAny) -> LayerRecord:
    """The record with the band starts of its received rows, when they are in banded stored order."""
    ty = record.tile.ty
    if len(xyz_city) == 0 or not is_stored_order(xyz_city, ty):
        return record  # rows sorted by x alone (a layer written before bands)
    return replace(record, bands=band_starts(xyz_city, ty))


class TileCache:
    """A vehicle's local copy of the tiles around it, kept current by differential fetches.

    `patch(query)` crops the cached tiles with the same library function the service uses, so the
    result equals the service's patch for the same query and map version. With `merged`, compacted
    tiles are held as their merged layer (a few voxels instead of every traversal's points): a patch
    is then exact for every query that keeps the traversals a merged layer stands for, as a vehicle's
    does; one that excludes one of them is refused (`FailedPrecondition`), to be asked of the service.
    The service sends tiles without the points a later traversal contradicted, so a query that keeps
    them (`keep_contradicted`), or that excludes a traversal whose contradictions shaped a tile, is
    refused too. Under the largest-k policy, a tile's layers rank by the points they hold here, after
    that filter (the service ranks by the points stored).
    """

    def __init__(
        self,
        client: MapTileClient,
        city: str,
        descriptor_dim: int,
        columns: Sequence[str] = (),
        merged: bool = False,
    ) -> None:
        self.client = client
        self.city = city
        self.descriptor_dim = descriptor_dim
        self.columns = tuple(columns)
        self.merged = merged
        self._lock = threading.Lock()
        self._tiles: dict[TileKey, tuple[str, list[tuple[LayerRecord, dict[str, NDArrayAny]]]]] = {}
        self._merged: dict[TileKey, MergedTile] = {}
        self._contradicted_by: dict[TileKey, tuple[LayerRecord, ...]] = {}

    @property
    def versions(self) -> dict[TileKey, str]:
        """Tile -> version held."""
        with self._lock:
            return {k: v for k, (v, _) in self._tiles.items()}

    def invalidate(self, tile: TileKey) -> None:
        """Forget a tile (e.g. on a Zenoh `tile updated` event); the next update fetches it again."""
        with self._lock:
            self._forget(tile)

    def update(self, city_T_ego: SE3, range_m: float, timeout_s: float | None = None) -> CacheStats:
        """Fetch new or changed tiles around the pose and drop those out of range."""
        header, layers = self.client.get_tiles(
            self.city, city_T_ego, range_m, self.versions, self.columns, timeout_s, merged=self.merged
        )
        received = 0
        with self._lock:
            for gone in header.remove:
                self._forget(wire.tile_from_proto(gone))
            for tile in header.tiles:
                entries = []
                for info in tile.layers:
                    cols = layers[info.layer_id]
                    received += sum(int(a.nbytes) for a in cols.values())
                    record = wire.layer_info_from_proto(
                        info, wire.bbox_of(cols["xyz_city"]), self.descriptor_dim
                    )
                    entries.append((with_bands(record, cols["xyz_city"]), cols))
                key = wire.tile_from_proto(tile.key)
                self._forget(key)
                self._tiles[key] = (tile.version, entries)
                if tile.merged_voxel_m > 0:
                    self._merged[key] = self._merged_tile(tile, entries)
                if tile.contradicted_by:
                    self._contradicted_by[key] = tuple(
                        wire.layer_info_from_proto(i, (0.0, 0.0, 0.0, 0.0), 0) for i in tile.contradicted_by
                    )
        return CacheStats(len(header.tiles), len(header.remove), len(header.unchanged), received)

    def _forget(self, tile: TileKey) -> None:
        """Drop a tile (call with the lock held)."""
        self._tiles.pop(tile, None)
        self._merged.pop(tile, None)
        self._contradicted_by.pop(tile, None)

    def _merged_tile(
        self, tile: maptile_pb2.TileInfo, entries: list[tuple[LayerRecord, dict[str, NDArrayAny]]]
    ) -> MergedTile:
        """A merged tile as retrieval reads it; the covered layers get the merged layer's bbox."""
        layer = entries[0][0]
        covered = tuple(wire.layer_info_from_proto(i, layer.bbox, self.descriptor_dim) for i in tile.covered)
        uncovered = tuple(record for record, _ in entries[1:])
        return MergedTile(layer, covered, uncovered, float(tile.merged_voxel_m))

    @staticmethod
    def _check_contradictions(
        query: PatchQuery,
        by_tile: Mapping[TileKey, object],
        contradicted_by: Mapping[TileKey, tuple[LayerRecord, ...]],
    ) -> None:
        """Refuse a query that the filtered tiles cannot answer.

        That is one that keeps contradicted points, or that excludes a traversal whose contradictions
        left points out of a tile in its range.
        """
        if query.keep_contradicted:
            raise FailedPrecondition(
                "keep_contradicted",
                "cached tiles hold no contradicted point; ask the service (MapTileClient.get_patch)",
            )
        cx, cy = query.center_xy
        offending = sorted(
            {
                r.traversal_id
                for tile in tiles_in_range(by_tile, query.city, cx, cy, query.range_m)
                for r in contradicted_by.get(tile, ())
                if is_excluded(r, query)
            }
        )
        if offending:
            raise FailedPrecondition(
                "query",
                f"it excludes {', '.join(offending)}, whose contradictions left points out of cached "
                "tiles; ask the service for this patch (MapTileClient.get_patch)",
            )

    def patch(self, query: PatchQuery) -> Patch:
        """The query answered from the cache alone.

        Raises:
            InvalidArgument: a query of another city.
            FailedPrecondition: the query excludes a traversal that a merged tile holds only merged
                or whose contradictions shaped a tile, or keeps contradicted points.
        """
        if query.city != self.city:
            raise InvalidArgument("city", f"this cache holds {self.city}, not {query.city}")
        with self._lock:
            merged = dict(self._merged)
            by_tile = {
                k: [*merged[k].covered, *merged[k].uncovered] if k in merged else [rec for rec, _ in entries]
                for k, (_, entries) in self._tiles.items()
            }
            data = {rec.layer_id: cols for _, entries in self._tiles.values() for rec, cols in entries}
            contradicted_by = dict(self._contradicted_by)
        self._check_contradictions(query, by_tile, contradicted_by)
        selected, excluded, considered = select_layers(by_tile, query, merged)
        absent = sorted({rec.tile for rec in selected if rec.layer_id not in data})
        if absent:
            raise FailedPrecondition(
                "query",
                f"it excludes a traversal that tiles {', '.join(str(t) for t in absent)} hold only merged "
                "in this cache; ask the service for this patch (MapTileClient.get_patch)",
            )
        return assemble_patch(
            [(rec, data[rec.layer_id]) for rec in selected], query, self.descriptor_dim, excluded, considered
        )
