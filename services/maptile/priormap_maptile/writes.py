"""Writes to the map: traversal sessions, layer uploads, commits, aborts and deletes.

A traversal's layers are written invisibly inside a session and become visible together at its
commit (`MapStore.put_manifest` is the commit point). Sessions share the catalog's lock, so that a
commit moves them into the catalog in one step. The map changes a commit brings
(`priormap.changes`) are checked before anything is written and stored just before the manifest.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from priormap.changes import TileChange, TraversalChanges
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted
from priormap.mapformat import (
    MAX_LAYER_POINTS,
    LayerPoints,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    column_specs,
    validate_id,
)
from priormap.row_bands import band_starts
from priormap_maptile.cache import ByteLRU
from priormap_maptile.catalog import Catalog, TileEvent
from priormap_maptile.layer_data import delete_layer_data, retire_layers
from priormap_maptile.uploads import LayerUpload, UploadBudget, UploadState

log = logging.getLogger(__name__)


@dataclass
class WriteSession:
    """An open traversal write: layers written but not yet visible."""

    session_id: str
    meta: TraversalMeta
    layers: dict[str, LayerRecord] = field(default_factory=dict)
    open_uploads: dict[int, TileKey] = field(default_factory=dict)
    last_active_s: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class WriteLimits:
    """What the writers of one service may hold at once.

    Attributes:
        session_ttl_s: an idle session expires after this long (its layers are deleted).
        max_uploads: layer uploads in progress, over all sessions.
        max_uploads_per_session: layer uploads in progress in one session.
        upload_buffer_bytes: bytes the uploads in progress may buffer together.
        max_sessions: open sessions.
    """

    session_ttl_s: float = 3600.0
    max_uploads: int = 16
    max_uploads_per_session: int = 4
    upload_buffer_bytes: int = 1 << 30
    max_sessions: int = 1024


class TraversalWrites:
    """Sessions, uploads and the commit protocol over one catalog and its store."""

    def __init__(
        self, catalog: Catalog, cache: ByteLRU, limits: WriteLimits, emit: Callable[[TileEvent], None]
    ) -> None:
        self.catalog = catalog
        self.store = catalog.store
        self.cache = cache
        self.descriptor_dim = catalog.descriptor_dim
        self.cities = catalog.cities
        self.session_ttl_s = limits.session_ttl_s
        self.max_uploads = limits.max_uploads
        self.max_uploads_per_session = limits.max_uploads_per_session
        self.max_sessions = limits.max_sessions
        self._emit = emit
        self._lock = catalog.lock
        self._upload_budget = UploadBudget(limits.upload_buffer_bytes)
        self._uploads: dict[int, LayerUpload] = {}  # streamed uploads in progress, by id()
        self._sessions: dict[str, WriteSession] = {}
        self._committing: dict[str, WriteSession] = {}  # claimed by a commit that is being written
        self._commit_lock = threading.Lock()  # orders commits and deletes; reads never take it
        self._janitor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="maptile-janitor")

    def close(self) -> None:
        """Finish the pending clean-ups."""
        self._janitor.shutdown(wait=True)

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
            self._janitor.submit(delete_layer_data, self.store, orphan.layer_id)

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
        points = points.in_stored_order(tile)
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
            bands=band_starts(points.xyz_city, tile.ty),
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
            delete_layer_data(self.store, replaced.layer_id)
        if session is None:
            delete_layer_data(self.store, record.layer_id)
            raise NotFound("session_id", f"session {session_id!r} ended while the layer was written")
        if cancelled:
            delete_layer_data(self.store, record.layer_id)
            raise FailedPrecondition("layer", "the upload was cancelled while its layer was written")

    def commit_traversal(
        self,
        session_id: str,
        layer_ids: Sequence[str],
        changes: TraversalChanges | Sequence[TileChange] | None = None,
    ) -> TraversalManifest:
        """Make every layer of the session visible at once, replacing an earlier ingest of the traversal.

        The manifest is written without the service lock (reads go on meanwhile); commits and
        deletes are serialised among themselves so that the store and the catalog agree. The changes
        document is written just before the manifest and names its version, so that only this
        manifest makes it count (a crash between the two leaves an orphan the catalog never reads).

        Args:
            session_id: from `begin_traversal`.
            layer_ids: the layers the writer put; must be exactly the session's layers.
            changes: the map changes the traversal found: its document, or bare tile changes (then
                the session's traversal's, observed at its start). A re-ingest without changes drops
                the earlier ingest's.

        Returns:
            The committed manifest.

        Raises:
            InvalidArgument: changes of another traversal, city or start time (nothing is committed;
                the session stays open).
        """
        with self._commit_lock:
            with self._lock:
                doc = self._changes_of(self._session(session_id).meta, changes)
                session = self._claim_for_commit(session_id, layer_ids)
                # Taken now: a refresh between the put and the catalog update may already hold the new one.
                previous = self.catalog.manifest(session.meta.traversal_id)
                stale = self.catalog.traversal_changes(session.meta.traversal_id) is not None
            manifest = self._manifest_of(session)
            try:
                if doc is not None:
                    self.store.put_changes(doc, manifest.version)
                self.store.put_manifest(manifest)  # the commit point
            except BaseException:
                with self._lock:  # not committed: the writer may retry
                    self._sessions[session_id] = self._committing.pop(session_id)
                raise
            if stale and doc is None:  # the earlier ingest's document, which no manifest names now
                self._delete_changes(manifest.meta.traversal_id)
            with self._lock:
                del self._committing[session_id]
                moved = self.catalog.apply_change(session.meta.traversal_id, manifest, doc)
                touched = {*manifest.tiles, *(previous.tiles if previous else ()), *moved}
                event = self.catalog.event("commit", manifest.meta, touched, doc)
        if previous is not None:
            retire_layers(self.store, self.cache, [layer.layer_id for layer in previous.layers])
        self._emit(event)
        return manifest

    @staticmethod
    def _changes_of(
        meta: TraversalMeta, changes: TraversalChanges | Sequence[TileChange] | None
    ) -> TraversalChanges | None:
        """The changes document of a commit, checked to be the session's traversal's (None: none)."""
        if changes is None:
            return None
        if not isinstance(changes, TraversalChanges):
            if any(not isinstance(c, TileChange) for c in changes):
                raise InvalidArgument("changes", "expected TileChange items")
            changes = TraversalChanges(meta.traversal_id, meta.city, meta.start_time_ns, tuple(changes))
        for name, theirs, ours in (
            ("traversal_id", changes.traversal_id, meta.traversal_id),
            ("city", changes.city, meta.city),
            ("observed_time_ns", changes.observed_time_ns, meta.start_time_ns),
        ):
            if theirs != ours:
                raise InvalidArgument(
                    f"changes.{name}", f"{theirs!r} is not the session's traversal's {ours!r}"
                )
        return changes if changes.tiles or changes.verdicts else None

    def _delete_changes(self, traversal_id: str) -> None:
        """Remove a changes document no manifest names; what fails is left to garbage collection."""
        try:
            self.store.delete_changes(traversal_id)
        except Exception:
            log.warning("could not delete the changes of %s; garbage collection will", traversal_id)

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

    def abort_traversal(self, session_id: str) -> None:
        """Drop an open session and the layers it wrote."""
        with self._lock:
            session = self._session(session_id)
            del self._sessions[session_id]
            self._cancel_uploads_of(session)
        self._delete_session_layers(session)

    def _delete_session_layers(self, session: WriteSession) -> None:
        for layer_id in session.layers:
            delete_layer_data(self.store, layer_id)

    def delete_traversal(self, traversal_id: str) -> tuple[TileKey, ...]:
        """Remove a committed traversal from retrieval at once; returns the tiles it covered."""
        validate_id(traversal_id, "traversal_id")
        with self._commit_lock:
            with self._lock:
                manifest = self.catalog.manifest(traversal_id)
            if manifest is None:
                raise NotFound("traversal_id", f"no committed traversal {traversal_id!r}")
            self.store.delete_manifest(traversal_id)  # the commit point; its changes go with it
            with self._lock:
                moved = self.catalog.apply_change(traversal_id, None)
                event = self.catalog.event("delete", manifest.meta, {*manifest.tiles, *moved})
            self._delete_changes(traversal_id)  # an orphan now: under the commit lock, before a re-ingest
        retire_layers(self.store, self.cache, [layer.layer_id for layer in manifest.layers])
        self._emit(event)
        return manifest.tiles

    def session_layer_ids(self) -> set[str]:
        """Layers that open or committing sessions wrote (kept from garbage collection)."""
        with self._lock:
            sessions = [*self._sessions.values(), *self._committing.values()]
            return {layer_id for s in sessions for layer_id in s.layers}
