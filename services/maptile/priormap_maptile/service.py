"""The map-tile service object: one façade over the catalog, the writes, the reads and compaction.

Every transport (gRPC, REST, Zenoh, Flight) is a thin adapter over one `MapTileService`. Methods are
synchronous and thread-safe; the asyncio transports call them in worker threads. The parts:

- `catalog.Catalog`: what is committed, indexed by tile (traversals, compactions, tile versions);
- `writes.TraversalWrites`: sessions, layer uploads, commit, abort and delete;
- `reads.MapReader`: patches and the differential tile fetch, through the byte cache;
- `compactor.TileCompactor`: merged layers per tile;
- `layer_data`: retiring and garbage-collecting unreferenced layer data.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence

import numpy as np

from priormap.changes import ConfirmedChange, TileChange, TraversalChanges
from priormap.geometry import SE3
from priormap.mapformat import (
    CompactionManifest,
    LayerPoints,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    validate_city,
)
from priormap.retrieval import Patch, PatchPlan, PatchQuery
from priormap_maptile.cache import ByteLRU
from priormap_maptile.catalog import (
    Catalog,
    TileCoverage,
    TileDetail,
    TileEvent,
    covered_layers,
    tile_version,
)
from priormap_maptile.compactor import CompactionResult, TileCompactor
from priormap_maptile.layer_data import collect_orphan_changes, garbage_collect
from priormap_maptile.reads import MAX_CACHED_TILES, MapReader, TileData, TileDiff, check_cached_count
from priormap_maptile.rebanding import RebandResult, rewrite_unbanded
from priormap_maptile.store import MapStore
from priormap_maptile.uploads import LayerUpload
from priormap_maptile.writes import TraversalWrites, WriteLimits, WriteSession

__all__ = [
    "MAX_CACHED_TILES",
    "CompactionResult",
    "MapTileService",
    "TileCoverage",
    "TileData",
    "TileDetail",
    "TileDiff",
    "TileEvent",
    "WriteSession",
    "check_cached_count",
    "covered_layers",
    "tile_version",
]

log = logging.getLogger(__name__)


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
        served = frozenset(validate_city(c) for c in cities) if cities else None
        self.store = store
        self.cache = ByteLRU(cache_bytes)
        self.catalog = Catalog(store, served, use_merged_layers)
        limits = WriteLimits(
            session_ttl_s, max_uploads, max_uploads_per_session, upload_buffer_bytes, max_sessions
        )
        self.writes = TraversalWrites(self.catalog, self.cache, limits, self._emit)
        self.reads = MapReader(
            self.catalog,
            self.cache,
            exclude_window_s=exclude_window_s,
            max_range_m=max_range_m,
            read_threads=read_threads,
        )
        self.compactor = TileCompactor(self.catalog, self.cache)
        self._listeners: list[Callable[[TileEvent], None]] = []
        self.refresh()

    @property
    def descriptor_dim(self) -> int:
        """D of every layer of this map."""
        return self.catalog.descriptor_dim

    @property
    def cities(self) -> frozenset[str] | None:
        """The cities this map is limited to (None: any)."""
        return self.catalog.cities

    # ------------------------------------------------------------- lifecycle

    def close(self) -> None:
        """Stop worker threads and release the store (after the tile being compacted, if any)."""
        self.compactor.close()
        self.reads.close()
        self.writes.close()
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

    def refresh(self) -> list[TileKey]:
        """Reload the catalog from the store (commits by other replicas); returns changed tiles."""
        return self.catalog.refresh()

    # ---------------------------------------------------------------- writes

    def begin_traversal(self, meta: TraversalMeta) -> str:
        """Open a write session for a traversal; nothing is visible until `commit_traversal`."""
        return self.writes.begin_traversal(meta)

    def open_layer(
        self, session_id: str, tile: TileKey, point_count: int, columns: Mapping[str, tuple[str, int]]
    ) -> LayerUpload:
        """Start a streamed layer upload (see `TraversalWrites.open_layer`)."""
        return self.writes.open_layer(session_id, tile, point_count, columns)

    def finish_layer(self, upload: LayerUpload) -> LayerRecord:
        """Validate a completed upload and write it to the store (still invisible)."""
        return self.writes.finish_layer(upload)

    def cancel_layer(self, upload: LayerUpload) -> None:
        """Undo an upload whose stream broke (idempotent)."""
        self.writes.cancel_layer(upload)

    def upload_stats(self) -> tuple[int, int]:
        """(uploads in progress, bytes they buffer)."""
        return self.writes.upload_stats()

    def put_layer(self, session_id: str, tile: TileKey, points: LayerPoints) -> LayerRecord:
        """In-process layer write (the gRPC path goes through open/finish_layer)."""
        return self.writes.put_layer(session_id, tile, points)

    def commit_traversal(
        self,
        session_id: str,
        layer_ids: Sequence[str],
        changes: TraversalChanges | Sequence[TileChange] | None = None,
    ) -> TraversalManifest:
        """Make the session's layers visible, with its changes (`TraversalWrites.commit_traversal`)."""
        return self.writes.commit_traversal(session_id, layer_ids, changes)

    def abort_traversal(self, session_id: str) -> None:
        """Drop an open session and the layers it wrote."""
        self.writes.abort_traversal(session_id)

    def delete_traversal(self, traversal_id: str) -> tuple[TileKey, ...]:
        """Remove a committed traversal from retrieval at once; returns the tiles it covered."""
        return self.writes.delete_traversal(traversal_id)

    def garbage_collect(self, grace_s: float = 3600.0) -> list[str]:
        """Delete layers nothing references, `grace_s` after their last use; returns their ids.

        These are left by crashed writers and compactions, abandoned sessions, replaced or deleted
        traversals and replaced merged layers. What is referenced is read under the one lock, so a
        commit that moves a session into the catalog meanwhile is seen on one side or the other.
        """
        with self.catalog.lock:
            referenced = (
                self.catalog.referenced_layer_ids()
                | self.writes.session_layer_ids()
                | self.compactor.in_progress()
            )
            committed_changes = self.catalog.committed_changes()
        collect_orphan_changes(self.store, committed_changes, grace_s)
        return garbage_collect(self.store, referenced, grace_s)

    def rewrite_unbanded(self, city: str = "") -> list[RebandResult]:
        """Rewrite the layers stored before row bands in banded order (`rebanding`); reload the catalog."""
        results = rewrite_unbanded(self.store, city)
        for result in results:
            for old_id in result.renamed:
                self.cache.discard_prefix(old_id)
        self.refresh()
        return results

    # ------------------------------------------------------------ compaction

    def compact(
        self,
        city: str = "",
        *,
        min_new_layers: int = 1,
        full: bool = False,
        tiles: Iterable[TileKey] | None = None,
    ) -> list[CompactionResult]:
        """Write merged layers (see `TileCompactor.compact`)."""
        return self.compactor.compact(city, min_new_layers=min_new_layers, full=full, tiles=tiles)

    def compactions(self, city: str = "") -> list[CompactionManifest]:
        """The committed compaction manifests (stale ones included), optionally of one city, by tile."""
        return self.catalog.compactions(city)

    # ------------------------------------------------------------- catalog

    def list_traversals(self, city: str = "") -> list[TraversalManifest]:
        """Committed traversals, optionally of one city, by id."""
        return self.catalog.list_traversals(city)

    def get_traversal(self, traversal_id: str) -> TraversalManifest:
        """One committed traversal."""
        return self.catalog.get_traversal(traversal_id)

    def coverage(self, city: str) -> list[TileCoverage]:
        """Per tile of a city: traversals covering it, points, version and latest change."""
        return self.catalog.coverage(city)

    def changes(
        self, city: str, since_ns: int = 0, min_score: float = 0.0
    ) -> list[tuple[TraversalChanges, TileChange]]:
        """A city's tile changes observed at or after `since_ns` with at least `min_score`, oldest first."""
        return self.catalog.changes(city, since_ns, min_score)

    def confirmed_changes(
        self, city: str, since_ns: int = 0, min_score: float = 0.0
    ) -> list[ConfirmedChange]:
        """The parts of a city's changes a later drive confirmed, confirmed at or after `since_ns`."""
        return self.catalog.confirmed_changes(city, since_ns, min_score)

    def change_records(
        self, city: str, tiles: Collection[TileKey], before_ns: int = 0
    ) -> list[TraversalChanges]:
        """The changes documents with a change in `tiles`, observed before `before_ns` (0: any time)."""
        return self.catalog.change_records(city, tiles, before_ns)

    def traversal_changes(self, traversal_id: str) -> TraversalChanges | None:
        """The changes a committed traversal was committed with, if any."""
        return self.catalog.traversal_changes(traversal_id)

    def cities_served(self) -> list[str]:
        """Cities with traversals (or configured)."""
        return self.catalog.cities_served()

    def layer_count(self) -> int:
        """Committed layers."""
        return self.catalog.layer_count()

    def tile_version(self, key: TileKey) -> str:
        """Current version of a tile ('' when empty)."""
        return self.catalog.tile_version(key)

    def tile_detail(self, key: TileKey) -> TileDetail:
        """A tile's layers, version and merged layer (NotFound for a tile without layers)."""
        return self.catalog.tile_detail(key)

    def tile_patch(self, key: TileKey, columns: Sequence[str] = ("xyz_ego", "rgb")) -> Patch:
        """Every prior point of one tile (its merged layer where there is one), about the tile's centre."""
        x0, y0, x1, y1 = key.bounds_m
        centre = SE3.from_yaw(0.0, np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0]))
        query = self.make_query(
            city=key.city, city_T_ego=centre, range_m=(x1 - x0) / 2, columns=tuple(columns)
        )
        return self.get_patch(query)

    # ------------------------------------------------------------ retrieval

    def make_query(self, **kwargs: object) -> PatchQuery:
        """A PatchQuery with this service's defaults (window, maximum range)."""
        return self.reads.make_query(**kwargs)

    def get_patch(self, query: PatchQuery) -> Patch:
        """The paper's query: prior points around the ego pose, excluding adjacent traversals."""
        return self.reads.get_patch(query)

    def plan_patch(self, query: PatchQuery) -> PatchPlan:
        """The crops of a patch without copying points (streaming transports send layer by layer)."""
        return self.reads.plan_patch(query)

    def stream_patch(self, query: PatchQuery) -> Patch | PatchPlan:
        """What a streaming transport sends: the plan of crops, or the patch when the query merges."""
        return self.reads.stream_patch(query)

    def get_tiles(
        self,
        city: str,
        city_T_ego: SE3,
        range_m: float,
        cached: Mapping[TileKey, str],
        columns: Sequence[str] = (),
        merged: bool = False,
    ) -> TileDiff:
        """Differential fetch: tiles in range that the client lacks or holds in an old version."""
        return self.reads.get_tiles(city, city_T_ego, range_m, cached, columns, merged)
