"""The map-tile service object: catalog, layer writes, retrieval, differential tile fetch, compaction.

Every transport (gRPC, REST, Zenoh) is a thin adapter over one `MapTileService`. Methods are
synchronous and thread-safe; the asyncio transports call them in worker threads.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

from priormap.compaction import VoxelState, merge_layers
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted
from priormap.geometry import SE3
from priormap.mapformat import (
    ACCUMULATOR_COLUMNS,
    MAX_LAYER_POINTS,
    STORED_COLUMNS,
    VOXEL_COLUMNS,
    VOXEL_SIZE_M,
    CompactionManifest,
    LayerPoints,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    column_specs,
    validate_city,
    validate_id,
)
from priormap.retrieval import (
    MergedTile,
    Patch,
    PatchPlan,
    PatchQuery,
    assemble_patch,
    columns_to_read,
    plan_patch,
    select_layers,
    tiles_in_range,
)
from priormap.typing import NDArrayAny
from priormap_maptile.cache import ByteLRU
from priormap_maptile.store import MapStore, StoreCorrupt
from priormap_maptile.uploads import LayerUpload, UploadBudget, UploadState

log = logging.getLogger(__name__)

# A differential fetch names the tiles a client holds: a vehicle keeps a few hundred (a 500 m range
# covers 21 x 21 tiles); the work of an answer grows with this list, so it is bounded.
MAX_CACHED_TILES = 65_536


def check_cached_count(count: int) -> None:
    """Raise InvalidArgument when a differential fetch names more cached tiles than allowed."""
    if count > MAX_CACHED_TILES:
        raise InvalidArgument(
            "cached", f"{count} tiles; a differential fetch names at most {MAX_CACHED_TILES}"
        )


@dataclass(frozen=True)
class TileEvent:
    """Published on every commit and delete: which tiles changed and their new versions."""

    kind: str  # "commit" | "delete"
    city: str
    traversal_id: str
    tiles: tuple[TileKey, ...]
    versions: Mapping[TileKey, str]  # "" for a tile that became empty
    time_ns: int


@dataclass(frozen=True)
class TileCoverage:
    """How many traversals cover a tile."""

    key: TileKey
    traversal_count: int
    point_count: int
    version: str


@dataclass(frozen=True, eq=False)
class TileData:
    """A whole tile as a caching client receives it: every committed layer with its columns."""

    key: TileKey
    version: str
    layers: tuple[tuple[LayerRecord, Mapping[str, NDArrayAny]], ...]


@dataclass(frozen=True, eq=False)
class TileDiff:
    """Answer of a differential fetch (Autoware's semantics, plus versions)."""

    tiles: tuple[TileData, ...]  # new or changed
    remove: tuple[TileKey, ...]  # cached, but out of range or now empty
    unchanged: tuple[TileKey, ...]  # cached and current
    columns: tuple[str, ...]


@dataclass
class WriteSession:
    """An open traversal write: layers written but not yet visible."""

    session_id: str
    meta: TraversalMeta
    layers: dict[str, LayerRecord] = field(default_factory=dict)
    open_uploads: dict[int, TileKey] = field(default_factory=dict)
    last_active_s: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class CompactionResult:
    """What compaction did to one tile.

    Attributes:
        tile: the tile.
        action: "incremental" (new layers merged into the previous merged layer), "full" (merged from
            the traversal layers alone) or "withdrawn" (the tile has no layers left).
        traversal_count: traversals the tile's merged layer now covers.
        merged_traversals: traversals whose layers this compaction read.
        voxel_count: rows of the new merged layer.
        seconds: time it took.
    """

    tile: TileKey
    action: Literal["incremental", "full", "withdrawn"]
    traversal_count: int
    merged_traversals: int
    voxel_count: int
    seconds: float


@dataclass(frozen=True)
class _CompactionJob:
    tile: TileKey
    new_layers: tuple[LayerRecord, ...]  # to merge (empty: withdraw the tile's merged layer)
    base: CompactionManifest | None  # the merged layer to merge them into, or None
    previous: CompactionManifest | None  # the tile's current compaction, replaced


def covered_layers(
    manifest: CompactionManifest, layers: Sequence[LayerRecord]
) -> tuple[LayerRecord, ...] | None:
    """The tile's layers a compaction covers, or None when it is stale.

    A compaction stands for a tile only while every (traversal, layer) pair it names is the
    traversal's current layer of the tile; a re-ingest or a delete of one of them makes it stale.
    """
    by_id = {layer.layer_id: layer for layer in layers}
    covered = []
    for traversal_id, layer_id in manifest.covers:
        layer = by_id.get(layer_id)
        if layer is None or layer.traversal_id != traversal_id:
            return None
        covered.append(layer)
    return tuple(covered)


def tile_version(layer_ids: Iterable[str]) -> str:
    """Version of a tile: a digest of the ids of its committed layers (identical on every replica)."""
    ids = sorted(layer_ids)
    if not ids:
        return ""
    return hashlib.blake2b("\n".join(ids).encode(), digest_size=8).hexdigest()


class MapTileService:
    """The sole owner of the tiled global prior map.

    Retrieval reads a tile's merged layer (see `compact`) where the query allows it, unless
    `use_merged_layers` is False; the per-traversal layers stay the source of truth either way.
    """

    def __init__(
        self,
        store: MapStore,
        *,
        cache_bytes: int = 1 << 30,
        exclude_window_s: float = 120.0,
        max_range_m: float = 500.0,
        cities: Iterable[str] | None = None,
        session_ttl_s: float = 3600.0,
        read_threads: int = 4,
        max_uploads: int = 16,
        max_uploads_per_session: int = 4,
        upload_buffer_bytes: int = 1 << 30,
        max_sessions: int = 1024,
        use_merged_layers: bool = True,
    ) -> None:
        self.store = store
        self.use_merged_layers = use_merged_layers
        self.descriptor_dim = store.descriptor_dim
        self.cache = ByteLRU(cache_bytes)
        self.exclude_window_s = exclude_window_s
        self.max_range_m = max_range_m
        self.cities = frozenset(validate_city(c) for c in cities) if cities else None
        self.session_ttl_s = session_ttl_s
        self.max_uploads = max_uploads
        self.max_sessions = max_sessions
        self.max_uploads_per_session = max_uploads_per_session
        self._upload_budget = UploadBudget(upload_buffer_bytes)
        self._uploads: dict[int, LayerUpload] = {}  # streamed uploads in progress, by id()
        self._lock = threading.RLock()
        self._manifests: dict[str, TraversalManifest] = {}
        self._generation = 0  # bumped by every local commit and delete (see refresh)
        self._by_tile: dict[str, dict[TileKey, list[LayerRecord]]] = {}
        self._versions: dict[TileKey, str] = {}
        self._compactions: dict[TileKey, CompactionManifest] = {}  # committed, stale ones included
        self._merged: dict[str, dict[TileKey, MergedTile]] = {}  # the usable ones, by city
        self._compacting: set[str] = set()  # merged layers being written (kept from garbage collection)
        self._compact_lock = threading.Lock()  # one compaction at a time; close waits for it
        self._closing = False
        self._sessions: dict[str, WriteSession] = {}
        self._committing: dict[str, WriteSession] = {}  # claimed by a commit that is being written
        self._commit_lock = threading.Lock()  # orders commits and deletes; reads never take it
        self._listeners: list[Callable[[TileEvent], None]] = []
        self._reader = ThreadPoolExecutor(max_workers=read_threads, thread_name_prefix="maptile-read")
        self._janitor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="maptile-janitor")
        self.refresh()

    # ------------------------------------------------------------- lifecycle

    def close(self) -> None:
        """Stop worker threads and release the store (after the tile being compacted, if any)."""
        self._closing = True
        with self._compact_lock:
            pass
        self._reader.shutdown(wait=True)
        self._janitor.shutdown(wait=True)
        self.store.close()

    def add_listener(self, callback: Callable[[TileEvent], None]) -> None:
        """Call `callback` after every commit and delete (outside the service lock)."""
        self._listeners.append(callback)

    def _emit(self, event: TileEvent) -> None:
        for callback in list(self._listeners):
            try:
                callback(event)
            except Exception:  # a broken listener must not fail the write that already committed
                log.exception("tile event listener failed")

    # ----------------------------------------------------------------- index

    def refresh(self) -> list[TileKey]:
        """Reload the catalog from the store (commits by other replicas); returns changed tiles.

        The store is listed without the lock (a listing on S3 takes a while); if this process commits
        or deletes meanwhile, the listing may predate that change, so it is discarded and taken again
        (the last attempt under the lock), never applied over a newer in-memory catalog.
        """
        for attempt in range(3):
            generation = self._generation
            if attempt == 2:
                with self._lock:
                    return self._apply_listing(*self._list_store())
            listing = self._list_store()
            with self._lock:
                if generation == self._generation:
                    return self._apply_listing(*listing)
        raise AssertionError("unreachable")

    def _list_store(self) -> tuple[dict[str, TraversalManifest], dict[TileKey, CompactionManifest]]:
        manifests = {m.meta.traversal_id: m for m in self.store.list_manifests()}
        return manifests, {c.tile: c for c in self.store.list_compactions()}

    def _apply_listing(
        self, manifests: dict[str, TraversalManifest], compactions: dict[TileKey, CompactionManifest]
    ) -> list[TileKey]:
        before = dict(self._versions)
        self._manifests = manifests
        self._compactions = compactions
        self._rebuild_index()
        return sorted(k for k in set(before) | set(self._versions) if before.get(k) != self._versions.get(k))

    def _rebuild_index(self) -> None:
        by_tile: dict[str, dict[TileKey, list[LayerRecord]]] = {}
        for manifest in self._manifests.values():
            for layer in manifest.layers:
                by_tile.setdefault(layer.tile.city, {}).setdefault(layer.tile, []).append(layer)
        self._by_tile = by_tile
        self._versions = {
            key: tile_version(layer.layer_id for layer in layers)
            for tiles in by_tile.values()
            for key, layers in tiles.items()
        }
        merged: dict[str, dict[TileKey, MergedTile]] = {}
        for tile in self._compactions:
            entry = self._merged_tile(tile)
            if entry is not None:
                merged.setdefault(tile.city, {})[tile] = entry
        self._merged = merged

    def _merged_tile(self, tile: TileKey) -> MergedTile | None:
        """The tile's usable merged layer, from the catalog as it is now (call with the lock held)."""
        manifest = self._compactions.get(tile)
        layers = self._by_tile.get(tile.city, {}).get(tile, [])
        if not self.use_merged_layers or manifest is None or not layers:
            return None
        covered = covered_layers(manifest, layers)
        if covered is None:
            return None
        record = LayerRecord(
            layer_id=manifest.layer_id,
            traversal_id="",
            log_id="",
            tile=tile,
            point_count=manifest.point_count,
            start_time_ns=min(r.start_time_ns for r in covered),
            end_time_ns=max(r.end_time_ns for r in covered),
            bbox=manifest.bbox,
            descriptor_dim=self.descriptor_dim,
            covers=manifest.covered_traversal_ids,
        )
        ids = manifest.covered_layer_ids
        uncovered = tuple(r for r in layers if r.layer_id not in ids)
        return MergedTile(record, covered, uncovered, manifest.voxel_size_m)

    def _retrieval_index(
        self, city: str
    ) -> tuple[Mapping[TileKey, Sequence[LayerRecord]], Mapping[TileKey, MergedTile]]:
        """A consistent snapshot of a readable city's layers and merged layers by tile."""
        with self._lock:
            self._check_city_readable(city)
            return self._by_tile.get(city, {}), self._merged.get(city, {})

    def _city_index(self, city: str) -> tuple[Mapping[TileKey, Sequence[LayerRecord]], Mapping[TileKey, str]]:
        """A consistent snapshot of a readable city's layers by tile and of the tile versions.

        The index is replaced as a whole on every change, never mutated, so the references taken
        under the lock stay consistent while the caller works on them without it.
        """
        with self._lock:
            self._check_city_readable(city)
            return self._by_tile.get(city, {}), self._versions

    def _check_city_readable(self, city: str) -> None:
        validate_city(city)
        if self.cities is not None:
            if city not in self.cities:
                raise NotFound(
                    "city", f"{city!r} is not served by this map (cities: {', '.join(sorted(self.cities))})"
                )
        elif city not in self._by_tile:
            raise NotFound("city", f"{city!r} has no traversals in this map")

    # ---------------------------------------------------------------- writes

    def begin_traversal(self, meta: TraversalMeta) -> str:
        """Open a write session for a traversal; nothing is visible until `commit_traversal`."""
        if self.cities is not None and meta.city not in self.cities:
            raise InvalidArgument("meta.city", f"{meta.city!r} is not a city of this map")
        if meta.descriptor_dim != self.descriptor_dim:
            raise FailedPrecondition(
                "meta.descriptor_dim", f"{meta.descriptor_dim} differs from the map's D={self.descriptor_dim}"
            )
        session = WriteSession(uuid.uuid4().hex, meta)
        with self._lock:
            expired = self._take_expired_sessions()
            if len(self._sessions) >= self.max_sessions:
                raise ResourceExhausted(
                    "session_id",
                    f"{len(self._sessions)} write sessions are open, the server's limit; "
                    "commit or abort one, or retry later",
                )
            self._sessions[session.session_id] = session
        for old in expired:
            self._delete_session_layers(old)
        return session.session_id

    def _take_expired_sessions(self) -> list[WriteSession]:
        """Remove idle sessions (call with the lock held; delete their layers after releasing it)."""
        now = time.monotonic()
        expired = [s for s in self._sessions.values() if now - s.last_active_s > self.session_ttl_s]
        for session in expired:
            del self._sessions[session.session_id]
            self._cancel_uploads_of(session)
        return expired

    def _session(self, session_id: str) -> WriteSession:
        session = self._sessions.get(session_id)
        if session is None:
            raise NotFound(
                "session_id", f"no open write session {session_id!r} (expired, committed or aborted)"
            )
        session.last_active_s = time.monotonic()
        return session

    def _session_for_tile(self, session_id: str, tile: TileKey) -> WriteSession:
        """The session, checked to accept an upload for `tile` (call with the lock held).

        A tile whose earlier layer in this session is written but not committed may be written
        again (the retry of a writer that never learned the first layer's id): the newer layer
        replaces it. Two uploads of one tile at the same time are refused.
        """
        session = self._session(session_id)
        if tile.city != session.meta.city:
            raise InvalidArgument(
                "tile.city", f"{tile.city!r} differs from the traversal's {session.meta.city!r}"
            )
        if tile in session.open_uploads.values():
            raise InvalidArgument(
                "tile", f"a layer for tile ({tile.tx}, {tile.ty}) is being written in this session"
            )
        return session

    def open_layer(
        self, session_id: str, tile: TileKey, point_count: int, columns: Mapping[str, tuple[str, int]]
    ) -> LayerUpload:
        """Start a layer upload; the session cannot commit until it finishes or is cancelled.

        `columns` are the columns the writer declares, name -> (dtype name, width); they must be the
        ones the map stores.

        Raises:
            InvalidArgument: a declared column the map does not store as declared, or a point count
                outside [1, MAX_LAYER_POINTS].
            ResourceExhausted: the layer exceeds the upload buffer budget, or the session or the
                server has as many uploads in progress as its limit allows.
        """
        self._check_declared_columns(columns)
        if not 1 <= point_count <= MAX_LAYER_POINTS:
            raise InvalidArgument("point_count", f"{point_count} is outside [1, {MAX_LAYER_POINTS}]")
        upload = LayerUpload(session_id, tile, point_count, self.descriptor_dim, self._upload_budget)
        if upload.declared_bytes > self._upload_budget.capacity_bytes:
            raise ResourceExhausted(
                "point_count",
                f"{point_count} points are {upload.declared_bytes} bytes, more than the server's "
                f"upload buffer of {self._upload_budget.capacity_bytes} bytes",
            )
        with self._lock:
            session = self._session_for_tile(session_id, tile)
            self._check_upload_slots(session)
            session.open_uploads[id(upload)] = tile
            self._uploads[id(upload)] = upload
        return upload

    def _check_declared_columns(self, declared: Mapping[str, tuple[str, int]]) -> None:
        """Every stored column declared with the map's dtype and width."""
        for name, (dtype, width) in column_specs(self.descriptor_dim).items():
            if declared.get(name) != (dtype.name, width):
                raise InvalidArgument(
                    f"columns.{name}",
                    f"declared {declared.get(name)}, the map stores ({dtype.name}, {width})",
                )

    def _check_upload_slots(self, session: WriteSession) -> None:
        """Raise ResourceExhausted when no further upload may start (call with the lock held)."""
        if len(session.open_uploads) >= self.max_uploads_per_session:
            raise ResourceExhausted(
                "session_id",
                f"{len(session.open_uploads)} layers of this session are being written, the limit "
                "per session; finish one first",
            )
        if len(self._uploads) >= self.max_uploads:
            raise ResourceExhausted(
                "layer", f"{len(self._uploads)} layer uploads are in progress, the server's limit; retry"
            )

    def upload_stats(self) -> tuple[int, int]:
        """(uploads in progress, bytes they buffer)."""
        with self._lock:
            return len(self._uploads), self._upload_budget.used_bytes

    def cancel_layer(self, upload: LayerUpload) -> None:
        """Undo an upload whose stream broke: its session is left as if it had never started it.

        Idempotent and safe at any point: while data arrives, while the layer is written (it is
        then dropped instead of joining the session), or after it joined the session but before
        the writer learned its id.
        """
        with self._lock:
            if upload.state is UploadState.CANCELLED:
                return
            upload.state = UploadState.CANCELLED
            self._uploads.pop(id(upload), None)
            session = self._sessions.get(upload.session_id)
            orphan = None
            if session is not None:
                session.open_uploads.pop(id(upload), None)
                orphan = session.layers.pop(upload.layer_id, None) if upload.layer_id else None
        upload.release()
        if orphan is not None:
            self._janitor.submit(self._delete_layer_data, orphan.layer_id)

    def _cancel_uploads_of(self, session: WriteSession) -> None:
        """Cancel the uploads of a session that ended (call with the lock held)."""
        for key in list(session.open_uploads):
            upload = self._uploads.pop(key, None)
            if upload is not None:
                upload.state = UploadState.CANCELLED
                self._janitor.submit(upload.release)
        session.open_uploads.clear()

    def finish_layer(self, upload: LayerUpload) -> LayerRecord:
        """Validate a completed upload and write it to the store (still invisible).

        On any failure the upload is cancelled; either way its buffers are released.
        """
        try:
            missing = upload.missing()
            if missing:
                raise FailedPrecondition(
                    "layer",
                    f"incomplete layer for tile ({upload.tile.tx}, {upload.tile.ty}): " + "; ".join(missing),
                )
            return self._write_layer(upload.session_id, upload.tile, upload.to_points(), upload)
        except BaseException:
            self.cancel_layer(upload)
            raise
        finally:
            upload.release()

    def put_layer(self, session_id: str, tile: TileKey, points: LayerPoints) -> LayerRecord:
        """In-process layer write (the gRPC path goes through open/finish_layer)."""
        with self._lock:
            session = self._session_for_tile(session_id, tile)
            token = object()
            session.open_uploads[id(token)] = tile
        try:
            return self._write_layer(session_id, tile, points)
        finally:
            with self._lock:
                session.open_uploads.pop(id(token), None)

    def _write_layer(
        self, session_id: str, tile: TileKey, points: LayerPoints, upload: LayerUpload | None = None
    ) -> LayerRecord:
        if points.descriptor_dim != self.descriptor_dim:
            raise InvalidArgument(
                "descriptor", f"width {points.descriptor_dim} differs from the map's D={self.descriptor_dim}"
            )
        points.check_in_tile(tile)
        points = points.sorted_by_x()
        with self._lock:
            meta = self._session(session_id).meta
        layer_id = self.store.new_layer_id()
        self.store.write_layer(layer_id, tile, meta.traversal_id, points)
        record = LayerRecord(
            layer_id=layer_id,
            traversal_id=meta.traversal_id,
            log_id=meta.log_id,
            tile=tile,
            point_count=points.point_count,
            start_time_ns=meta.start_time_ns,
            end_time_ns=meta.end_time_ns,
            bbox=points.bbox(),
            descriptor_dim=points.descriptor_dim,
        )
        self._add_to_session(session_id, record, upload)
        return record

    def _add_to_session(self, session_id: str, record: LayerRecord, upload: LayerUpload | None) -> None:
        """Put a written layer into its session, replacing an uncommitted layer of the same tile.

        A layer whose session ended or whose upload was cancelled meanwhile is deleted instead.
        """
        with self._lock:
            session = self._sessions.get(session_id)
            cancelled = upload is not None and upload.state is UploadState.CANCELLED
            replaced = None
            if session is not None and not cancelled:
                replaced = next((r for r in session.layers.values() if r.tile == record.tile), None)
                if replaced is not None:
                    del session.layers[replaced.layer_id]
                session.layers[record.layer_id] = record
                if upload is not None:
                    upload.state, upload.layer_id = UploadState.WRITTEN, record.layer_id
                    self._uploads.pop(id(upload), None)
                    session.open_uploads.pop(id(upload), None)
        if replaced is not None:
            self._delete_layer_data(replaced.layer_id)
        if session is None:
            self._delete_layer_data(record.layer_id)
            raise NotFound("session_id", f"session {session_id!r} ended while the layer was written")
        if cancelled:
            self._delete_layer_data(record.layer_id)
            raise FailedPrecondition("layer", "the upload was cancelled while its layer was written")

    def _delete_layer_data(self, layer_id: str) -> None:
        """Delete an uncommitted layer's data; what fails is left to garbage collection."""
        try:
            self.store.delete_layer(layer_id)
        except Exception:  # unreferenced data is removed later by garbage_collect
            log.warning("could not delete layer %s; garbage collection will", layer_id)

    def commit_traversal(self, session_id: str, layer_ids: Sequence[str]) -> TraversalManifest:
        """Make every layer of the session visible at once, replacing an earlier ingest of the traversal.

        The manifest is written without the service lock (reads go on meanwhile); commits and
        deletes are serialised among themselves so that the store and the catalog agree.

        Args:
            session_id: from `begin_traversal`.
            layer_ids: the layers the writer put; must be exactly the session's layers.

        Returns:
            The committed manifest.
        """
        with self._commit_lock:
            with self._lock:
                session = self._claim_for_commit(session_id, layer_ids)
                # Taken now: a refresh between the put and the catalog update may already hold the new one.
                previous = self._manifests.get(session.meta.traversal_id)
            manifest = self._manifest_of(session)
            try:
                self.store.put_manifest(manifest)  # the commit point
            except BaseException:
                with self._lock:  # not committed: the writer may retry
                    self._sessions[session_id] = self._committing.pop(session_id)
                raise
            with self._lock:
                del self._committing[session_id]
                self._apply_change(session.meta.traversal_id, manifest)
                touched = set(manifest.tiles) | (set(previous.tiles) if previous else set())
                event = self._event("commit", manifest.meta, touched)
        if previous is not None:
            self._retire_layers(layer.layer_id for layer in previous.layers)
        self._emit(event)
        return manifest

    def _claim_for_commit(self, session_id: str, layer_ids: Sequence[str]) -> WriteSession:
        """Check that the session can commit exactly `layer_ids` and take it out of the open sessions.

        Call with the lock held. The session stays referenced (for garbage collection) until the
        commit is decided.
        """
        session = self._session(session_id)
        if session.open_uploads:
            tiles = ", ".join(f"({t.tx}, {t.ty})" for t in session.open_uploads.values())
            raise FailedPrecondition("layer_ids", f"layers still being written for tiles {tiles}")
        wanted, have = set(layer_ids), set(session.layers)
        if wanted - have:
            raise FailedPrecondition(
                "layer_ids", f"unknown or incomplete layers: {', '.join(sorted(wanted - have))}"
            )
        if have - wanted:
            raise FailedPrecondition(
                "layer_ids", f"the session also holds layers {', '.join(sorted(have - wanted))}"
            )
        if not have:
            raise FailedPrecondition("layer_ids", "a traversal needs at least one layer")
        del self._sessions[session_id]
        self._committing[session_id] = session
        return session

    @staticmethod
    def _manifest_of(session: WriteSession) -> TraversalManifest:
        layers = tuple(sorted(session.layers.values(), key=lambda r: (r.tile, r.layer_id)))
        return TraversalManifest(
            meta=session.meta,
            layers=layers,
            committed_time_ns=time.time_ns(),
            version=uuid.uuid4().hex,
            tiles=tuple(sorted({r.tile for r in layers})),
        )

    def _apply_change(self, traversal_id: str, manifest: TraversalManifest | None) -> None:
        """Record a local commit (a manifest) or delete (None) in the catalog; call with the lock held."""
        self._generation += 1
        if manifest is None:
            del self._manifests[traversal_id]
        else:
            self._manifests[traversal_id] = manifest
        self._rebuild_index()

    def abort_traversal(self, session_id: str) -> None:
        """Drop an open session and the layers it wrote."""
        with self._lock:
            session = self._session(session_id)
            del self._sessions[session_id]
            self._cancel_uploads_of(session)
        self._delete_session_layers(session)

    def _delete_session_layers(self, session: WriteSession) -> None:
        for layer_id in session.layers:
            self._delete_layer_data(layer_id)

    def delete_traversal(self, traversal_id: str) -> tuple[TileKey, ...]:
        """Remove a committed traversal from retrieval at once; returns the tiles it covered."""
        validate_id(traversal_id, "traversal_id")
        with self._commit_lock:
            with self._lock:
                manifest = self._manifests.get(traversal_id)
            if manifest is None:
                raise NotFound("traversal_id", f"no committed traversal {traversal_id!r}")
            self.store.delete_manifest(traversal_id)
            with self._lock:
                self._apply_change(traversal_id, None)
                event = self._event("delete", manifest.meta, set(manifest.tiles))
        self._retire_layers(layer.layer_id for layer in manifest.layers)
        self._emit(event)
        return manifest.tiles

    def _event(self, kind: str, meta: TraversalMeta, tiles: set[TileKey]) -> TileEvent:
        ordered = tuple(sorted(tiles))
        return TileEvent(
            kind,
            meta.city,
            meta.traversal_id,
            ordered,
            {t: self._versions.get(t, "") for t in ordered},
            time.time_ns(),
        )

    def _retire_layers(self, layer_ids: Iterable[str]) -> None:
        """Layers no manifest names any more: drop them from the cache, keep their data for readers.

        A read may have chosen them just before the change; `garbage_collect` deletes them once the
        grace period has passed since now.
        """
        now_ns = time.time_ns()
        for layer_id in layer_ids:
            self.cache.discard_prefix(layer_id)
            try:
                self.store.mark_layer_retired(layer_id, now_ns)
            except Exception:  # garbage collection then counts from the layer's creation
                log.warning("could not mark layer %s retired", layer_id)

    def garbage_collect(self, grace_s: float = 3600.0) -> list[str]:
        """Delete layers no manifest names and no open session owns, `grace_s` after their last use.

        These are left by crashed writers and compactions, abandoned sessions, replaced or deleted
        traversals and replaced merged layers.
        A layer's age counts from its creation, or from its retirement when a commit replaced it or
        a delete removed it: younger layers may belong to a writer on another replica that has not
        committed yet, or be read by a request that chose them before the change.
        """
        with self._lock:
            referenced = {layer.layer_id for m in self._manifests.values() for layer in m.layers}
            sessions = [*self._sessions.values(), *self._committing.values()]
            referenced |= {lid for s in sessions for lid in s.layers}
            referenced |= {c.layer_id for c in self._compactions.values()} | self._compacting
        now_ns = time.time_ns()
        removed = []
        for layer_id in self.store.list_layer_ids():
            if layer_id in referenced:
                continue
            attrs = self.store.layer_attributes(layer_id) or {}
            last_used = max(int(attrs.get("created_time_ns", 0)), int(attrs.get("retired_time_ns", 0)))
            if now_ns - last_used >= grace_s * 1e9:
                self.store.delete_layer(layer_id)
                removed.append(layer_id)
        return removed

    # ------------------------------------------------------------ compaction

    def compact(
        self,
        city: str = "",
        *,
        min_new_layers: int = 1,
        full: bool = False,
        tiles: Iterable[TileKey] | None = None,
    ) -> list[CompactionResult]:
        """Write merged layers: per tile, one layer of 0.2 m voxels over its traversals.

        A tile is compacted when its layers include at least `min_new_layers` that its merged layer
        does not cover; those are merged into the previous merged layer (incremental). A tile whose
        merged layer is stale (a covered traversal was re-ingested or deleted) is merged again from
        its traversal layers, as is every tile with layers when `full` is set. Each tile is committed
        on its own, atomically (`MapStore.put_compaction`); the replaced merged layer is retired.

        Args:
            city: only this city ("" for all).
            min_new_layers: uncovered layers that make a tile worth compacting, >= 1.
            full: merge every tile from its traversal layers, ignoring previous merged layers.
            tiles: only these tiles (None: all).

        Returns:
            What was done, per compacted tile, in tile order.

        Raises:
            InvalidArgument: a bad city or `min_new_layers`.
        """
        if city:
            validate_city(city)
        if min_new_layers < 1:
            raise InvalidArgument("min_new_layers", f"{min_new_layers} must be >= 1")
        only = None if tiles is None else frozenset(tiles)
        with self._compact_lock:
            results = []
            for job in self._compaction_jobs(city, min_new_layers, full, only):
                if self._closing:
                    break
                try:
                    results.append(self._compact_tile(job))
                except StoreCorrupt as exc:  # a layer changed under us; the next run sees the new catalog
                    log.warning("compaction of tile %s skipped: %s", job.tile, exc)
            return results

    def compactions(self, city: str = "") -> list[CompactionManifest]:
        """The committed compaction manifests (stale ones included), optionally of one city, by tile."""
        with self._lock:
            found = list(self._compactions.values())
        return sorted((c for c in found if not city or c.tile.city == city), key=lambda c: c.tile)

    def _compaction_jobs(
        self, city: str, min_new_layers: int, full: bool, only: frozenset[TileKey] | None
    ) -> list[_CompactionJob]:
        """The tiles to compact and what to merge, from a snapshot of the catalog."""
        with self._lock:
            by_tile = {
                k: v for c, tiles in self._by_tile.items() if not city or c == city for k, v in tiles.items()
            }
            compactions = {k: v for k, v in self._compactions.items() if not city or k.city == city}
        jobs = []
        for tile in sorted(set(by_tile) | set(compactions)):
            if only is not None and tile not in only:
                continue
            layers = sorted(by_tile.get(tile, []), key=lambda r: (r.traversal_id, r.layer_id))
            previous = compactions.get(tile)
            if not layers:
                jobs.append(_CompactionJob(tile, (), None, previous))
                continue
            covered = None if previous is None else covered_layers(previous, layers)
            if full or covered is None:
                if full or previous is not None or len(layers) >= min_new_layers:
                    jobs.append(_CompactionJob(tile, tuple(layers), None, previous))
                continue
            ids = previous.covered_layer_ids if previous is not None else frozenset()
            new = tuple(r for r in layers if r.layer_id not in ids)
            if len(new) >= min_new_layers:
                jobs.append(_CompactionJob(tile, new, previous, previous))
        return jobs

    def _compact_tile(self, job: _CompactionJob) -> CompactionResult:
        """Merge, write and commit one tile's merged layer (or withdraw it)."""
        start = time.perf_counter()
        if not job.new_layers:
            self.store.delete_compaction(job.tile)
            self._set_compaction(job.tile, None)
            if job.previous is not None:
                self._retire_layers([job.previous.layer_id])
            return CompactionResult(job.tile, "withdrawn", 0, 0, 0, time.perf_counter() - start)
        state = merge_layers(self._base_state(job.base), self._layer_inputs(job.new_layers))
        columns = state.to_columns()
        covers = tuple(sorted({*(job.base.covers if job.base else ()), *self._pairs(job.new_layers)}))
        layer_id = self.store.new_layer_id()
        with self._lock:
            self._compacting.add(layer_id)
        try:
            self.store.write_merged_layer(layer_id, job.tile, columns, len(covers))
            xyz = columns["xyz_city"]
            lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
            manifest = CompactionManifest(
                tile=job.tile,
                layer_id=layer_id,
                point_count=state.voxel_count,
                bbox=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                covers=covers,
                voxel_size_m=VOXEL_SIZE_M,
                committed_time_ns=time.time_ns(),
                version=uuid.uuid4().hex,
            )
            self.store.put_compaction(manifest)  # the commit point
        except BaseException:
            with self._lock:
                self._compacting.discard(layer_id)
            self._delete_layer_data(layer_id)
            raise
        self._set_compaction(job.tile, manifest, layer_id)
        if job.previous is not None:
            self._retire_layers([job.previous.layer_id])
        return CompactionResult(
            job.tile,
            "incremental" if job.base is not None else "full",
            len(covers),
            len(job.new_layers),
            state.voxel_count,
            time.perf_counter() - start,
        )

    @staticmethod
    def _pairs(layers: Iterable[LayerRecord]) -> list[tuple[str, str]]:
        return [(r.traversal_id, r.layer_id) for r in layers]

    def _base_state(self, base: CompactionManifest | None) -> VoxelState | None:
        if base is None:
            return None
        names = (*VOXEL_COLUMNS, *ACCUMULATOR_COLUMNS)
        return VoxelState.of_merged_layer(
            self.store.read_layer_columns(base.layer_id, base.point_count, names)
        )

    def _layer_inputs(
        self, layers: Sequence[LayerRecord]
    ) -> Iterable[tuple[Mapping[str, NDArrayAny], int, int]]:
        """Each layer's stored columns, read one at a time (not through the patch cache)."""
        for layer in layers:
            columns = self.store.read_layer_columns(layer.layer_id, layer.point_count)
            yield columns, layer.start_time_ns, layer.end_time_ns

    def _set_compaction(self, tile: TileKey, manifest: CompactionManifest | None, written: str = "") -> None:
        """Record a committed (or withdrawn) compaction in the catalog; the city's index is replaced."""
        with self._lock:
            self._generation += 1
            self._compacting.discard(written)
            if manifest is None:
                self._compactions.pop(tile, None)
            else:
                self._compactions[tile] = manifest
            city = dict(self._merged.get(tile.city, {}))
            entry = self._merged_tile(tile)
            if entry is None:
                city.pop(tile, None)
            else:
                city[tile] = entry
            self._merged = {**self._merged, tile.city: city}

    # ------------------------------------------------------------- catalog

    def list_traversals(self, city: str = "") -> list[TraversalManifest]:
        """Committed traversals, optionally of one city, by id."""
        if city:
            validate_city(city)
        with self._lock:
            manifests = list(self._manifests.values())
        return sorted(
            (m for m in manifests if not city or m.meta.city == city), key=lambda m: m.meta.traversal_id
        )

    def get_traversal(self, traversal_id: str) -> TraversalManifest:
        """One committed traversal."""
        validate_id(traversal_id, "traversal_id")
        with self._lock:
            manifest = self._manifests.get(traversal_id)
        if manifest is None:
            raise NotFound("traversal_id", f"no committed traversal {traversal_id!r}")
        return manifest

    def coverage(self, city: str) -> list[TileCoverage]:
        """Per tile of a city: traversals covering it, points and version."""
        tiles, versions = self._city_index(city)
        return [
            TileCoverage(
                key,
                len({r.traversal_id for r in layers}),
                sum(r.point_count for r in layers),
                versions[key],
            )
            for key, layers in sorted(tiles.items())
        ]

    def cities_served(self) -> list[str]:
        """Cities with traversals (or configured)."""
        with self._lock:
            found = set(self._by_tile)
        return sorted(found | set(self.cities or ()))

    def layer_count(self) -> int:
        """Committed layers."""
        with self._lock:
            return sum(len(m.layers) for m in self._manifests.values())

    # ------------------------------------------------------------ retrieval

    def make_query(self, **kwargs: object) -> PatchQuery:
        """A PatchQuery with this service's defaults (window, maximum range)."""
        kwargs.setdefault("exclude_window_s", self.exclude_window_s)
        return PatchQuery(max_range_m=self.max_range_m, **kwargs)  # type: ignore[arg-type]  # validated there

    def get_patch(self, query: PatchQuery) -> Patch:
        """The paper's query: prior points around the ego pose, excluding adjacent traversals."""
        sources, excluded, considered = self._patch_sources(query)
        return assemble_patch(sources, query, self.descriptor_dim, excluded, considered)

    def plan_patch(self, query: PatchQuery) -> PatchPlan:
        """The crops of a patch without copying points (streaming transports send layer by layer)."""
        sources, excluded, considered = self._patch_sources(query)
        return plan_patch(sources, query, self.descriptor_dim, excluded, considered)

    def stream_patch(self, query: PatchQuery) -> Patch | PatchPlan:
        """What a streaming transport sends: the plan of crops, or the patch when the query merges.

        A merge needs every point first; otherwise the layers are cropped one by one as they are sent.
        """
        return self.get_patch(query) if query.merge_voxel_m > 0 else self.plan_patch(query)

    def _patch_sources(
        self, query: PatchQuery
    ) -> tuple[list[tuple[LayerRecord, dict[str, NDArrayAny]]], list[str], int]:
        for attempt in range(2):
            tiles, merged = self._retrieval_index(query.city)
            selected, excluded, considered = select_layers(tiles, query, merged)
            try:
                columns = self._read_columns([(layer, columns_to_read(layer, query)) for layer in selected])
            except StoreCorrupt:
                if attempt:
                    raise
                self.refresh()  # another replica replaced or deleted a layer meanwhile
                continue
            return [(layer, columns[layer.layer_id]) for layer in selected], excluded, considered
        raise AssertionError("unreachable")

    def _read_columns(
        self, wanted: Sequence[tuple[LayerRecord, Sequence[str]]]
    ) -> dict[str, dict[str, NDArrayAny]]:
        """The named columns of each layer, from the cache or (in parallel) from the store."""
        out: dict[str, dict[str, NDArrayAny]] = {}
        missing: list[tuple[LayerRecord, tuple[str, ...]]] = []
        for layer, names in wanted:
            cols: dict[str, NDArrayAny] = {}
            absent = []
            for name in names:
                value = self.cache.get((layer.layer_id, name))
                if value is None:
                    absent.append(name)
                else:
                    cols[name] = value
            out[layer.layer_id] = cols
            if absent:
                missing.append((layer, tuple(absent)))
        if missing:

            def load(item: tuple[LayerRecord, tuple[str, ...]]) -> tuple[str, dict[str, NDArrayAny]]:
                layer, absent = item
                return layer.layer_id, self.store.read_layer_columns(
                    layer.layer_id, layer.point_count, absent
                )

            for layer_id, loaded in self._reader.map(load, missing):
                for name, value in loaded.items():
                    self.cache.put((layer_id, name), value)
                    out[layer_id][name] = value
        return out

    def get_tiles(
        self,
        city: str,
        city_T_ego: SE3,
        range_m: float,
        cached: Mapping[TileKey, str],
        columns: Sequence[str] = (),
    ) -> TileDiff:
        """Differential fetch: tiles in range that the client lacks or holds in an old version.

        Args:
            city: city code.
            city_T_ego: the client's pose.
            range_m: L-infinity half width of the area the client keeps.
            cached: tile -> version the client holds.
            columns: stored columns to send (default: all).

        Returns:
            New or changed tiles in full, cached tiles to remove, and cached tiles that are current.
        """
        names = tuple(columns) or STORED_COLUMNS
        unknown = [c for c in names if c not in STORED_COLUMNS]
        if unknown:
            raise InvalidArgument(
                "columns", f"unknown column {unknown[0]!r}; known: {', '.join(STORED_COLUMNS)}"
            )
        if "xyz_city" not in names:
            raise InvalidArgument("columns", "xyz_city is always sent; include it")
        probe = self.make_query(city=city, city_T_ego=city_T_ego, range_m=range_m)
        check_cached_count(len(cached))
        for key in cached:
            if key.city != city:
                raise InvalidArgument("cached", f"tile {key} is not in city {city}")
        cx, cy = probe.center_xy
        for attempt in range(2):
            tiles, all_versions = self._city_index(city)
            in_range = {
                k: sorted(tiles[k], key=lambda r: (r.traversal_id, r.layer_id))
                for k in tiles_in_range(tiles, city, cx, cy, range_m)
            }
            versions = {k: all_versions[k] for k in in_range}
            send = [k for k, v in sorted(versions.items()) if cached.get(k) != v]
            try:
                data = self._read_columns([(layer, names) for k in send for layer in in_range[k]])
            except StoreCorrupt:
                if attempt:
                    raise
                self.refresh()  # another replica replaced or deleted a layer meanwhile
                continue
            out = tuple(
                TileData(k, versions[k], tuple((layer, data[layer.layer_id]) for layer in in_range[k]))
                for k in send
            )
            unchanged = tuple(sorted(k for k in versions if k in cached and cached[k] == versions[k]))
            remove = tuple(sorted(k for k in cached if k not in versions))
            return TileDiff(out, remove, unchanged, names)
        raise AssertionError("unreachable")

    def tile_version(self, key: TileKey) -> str:
        """Current version of a tile ('' when empty)."""
        with self._lock:
            return self._versions.get(key, "")
