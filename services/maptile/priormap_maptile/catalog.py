"""The map-tile service's catalog: what is committed (traversals, their changes, compactions), by tile.

The index is replaced as a whole on every change, never mutated, so references taken under the lock
stay consistent while a caller works on them without it.

A traversal's changes (`priormap.changes`) are loaded with its manifest, and only when committed with
it (the document names the manifest's version): an orphan left by a crashed commit is never read. A
tile that a later traversal contradicted has a version that names the contradicting commits, so a
caching client fetches it again when the points served of it change.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass

from priormap.changes import ConfirmedChange, TileChange, TraversalChanges
from priormap.errors import InvalidArgument, NotFound
from priormap.mapformat import (
    CompactionManifest,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    validate_city,
    validate_id,
)
from priormap.retrieval import MergedTile
from priormap_maptile.change_index import EMPTY, CityChanges, check_change_filter, city_changes
from priormap_maptile.store import MapStore, StoreCorrupt

MAX_RECORD_TILES = 4096  # tiles per ListChanges request (a drive spans tens)

ByTile = Mapping[TileKey, Sequence[LayerRecord]]
Listing = tuple[dict[str, TraversalManifest], dict[str, TraversalChanges], dict[TileKey, CompactionManifest]]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TileEvent:
    """Published on every commit and delete: which tiles changed and their new versions.

    A commit that came with map changes also carries them (`changes`): one `tile changed` event each.
    """

    kind: str  # "commit" | "delete"
    city: str
    traversal_id: str
    tiles: tuple[TileKey, ...]
    versions: Mapping[TileKey, str]  # "" for a tile that became empty
    time_ns: int
    changes: TraversalChanges | None = None


@dataclass(frozen=True)
class TileCoverage:
    """How many traversals cover a tile, and its latest change (score 0 and time 0: none)."""

    key: TileKey
    traversal_count: int
    point_count: int
    version: str
    change_score: float = 0.0
    last_changed_ns: int = 0


@dataclass(frozen=True)
class TileDetail:
    """One tile as the coverage viewer shows it.

    Attributes:
        key: the tile.
        version: its version.
        layers: its committed traversal layers, by traversal.
        merged: its usable merged layer (tile compaction), or None.
    """

    key: TileKey
    version: str
    layers: tuple[LayerRecord, ...]
    merged: MergedTile | None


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


class Catalog:
    """Committed manifests and compactions, their layers by tile, tile versions and usable merged layers.

    `lock` is the service's one lock: the write sessions (`priormap_maptile.writes`) hold it too, so
    that a commit moves a session's layers into the catalog in one step.
    """

    def __init__(self, store: MapStore, cities: frozenset[str] | None, use_merged_layers: bool) -> None:
        self.store = store
        self.descriptor_dim = store.descriptor_dim
        self.cities = cities
        self.use_merged_layers = use_merged_layers
        self.lock = threading.RLock()
        self._manifests: dict[str, TraversalManifest] = {}
        self._changes: dict[str, TraversalChanges] = {}  # of committed traversals, by traversal id
        # As last listed: (stamp, manifest, its changes).
        self._stamped: dict[str, tuple[str, TraversalManifest, TraversalChanges | None]] = {}
        self._generation = 0  # bumped by every local commit, delete and compaction (see refresh)
        self._by_tile: dict[str, dict[TileKey, list[LayerRecord]]] = {}
        self._versions: dict[TileKey, str] = {}
        self._compactions: dict[TileKey, CompactionManifest] = {}  # committed, stale ones included
        self._merged: dict[str, dict[TileKey, MergedTile]] = {}  # the usable ones, by city
        # The usable ones that no traversal contradicted after one they cover started (see
        # `retrieval_index`), by city.
        self._merged_clean: dict[str, dict[TileKey, MergedTile]] = {}
        self._city_changes: dict[str, CityChanges] = {}

    # ------------------------------------------------------------ loading

    def refresh(self) -> list[TileKey]:
        """Reload from the store (commits by other replicas); returns changed tiles.

        The store is listed without the lock (a listing on S3 takes a while); if this process commits
        or deletes meanwhile, the listing may predate that change, so it is discarded and taken again
        (the last attempt under the lock), never applied over a newer in-memory catalog.
        """
        for attempt in range(3):
            generation = self._generation
            if attempt == 2:
                with self.lock:
                    return self._apply_listing(*self._list_store())
            listing = self._list_store()
            with self.lock:
                if generation == self._generation:
                    return self._apply_listing(*listing)
        raise AssertionError("unreachable")

    def _list_store(self) -> Listing:
        """The store's manifests and changes, reading only those whose manifest stamp moved since.

        A manifest replaced between the listing and its read is read new with the old stamp, so the
        next refresh reads it once more: the catalog converges and never keeps a stale manifest. Its
        changes are read after it and were written before it, so they are those it was committed with.
        """
        known = self._stamped
        stamped: dict[str, tuple[str, TraversalManifest, TraversalChanges | None]] = {}
        for traversal_id, stamp in self.store.manifest_stamps().items():
            held = known.get(traversal_id)
            if held is not None and held[0] == stamp:
                stamped[traversal_id] = held
                continue
            manifest = self.store.read_manifest(traversal_id)
            if manifest is not None:  # None: deleted since the listing
                stamped[traversal_id] = (stamp, manifest, self._read_changes(manifest))
        self._stamped = stamped
        manifests = {m.meta.traversal_id: m for _, m, _ in stamped.values()}
        docs = {m.meta.traversal_id: c for _, m, c in stamped.values() if c is not None}
        return manifests, docs, {c.tile: c for c in self.store.list_compactions()}

    def _read_changes(self, manifest: TraversalManifest) -> TraversalChanges | None:
        """The changes a manifest was committed with; a corrupt document is logged and left out."""
        try:
            return self.store.read_changes(manifest.meta.traversal_id, manifest.version)
        except StoreCorrupt as exc:  # the layers stay served; only their evidence of change is lost
            log.warning("changes of traversal %s ignored: %s", manifest.meta.traversal_id, exc)
            return None

    def _apply_listing(
        self,
        manifests: dict[str, TraversalManifest],
        docs: dict[str, TraversalChanges],
        compactions: dict[TileKey, CompactionManifest],
    ) -> list[TileKey]:
        before = dict(self._versions)
        moved = {t for t in set(docs) | set(self._changes) if docs.get(t) is not self._changes.get(t)}
        cities = {d.city for t in moved for d in (docs.get(t), self._changes.get(t)) if d is not None}
        self._manifests = manifests
        self._changes = docs
        self._compactions = compactions
        self._rebuild_index(cities)
        return self._moved_since(before)

    def _moved_since(self, before: Mapping[TileKey, str]) -> list[TileKey]:
        """Tiles whose version differs from `before`."""
        return sorted(k for k in set(before) | set(self._versions) if before.get(k) != self._versions.get(k))

    def _rebuild_changes(self, cities: Iterable[str]) -> None:
        """Index again the changes of these cities (their documents changed)."""
        rebuilt = dict(self._city_changes)
        for city in cities:
            docs = [d for d in self._changes.values() if d.city == city]
            if docs:
                rebuilt[city] = city_changes(docs, self._manifests)
            else:
                rebuilt.pop(city, None)
        self._city_changes = rebuilt

    def _rebuild_index(self, changed_cities: Iterable[str] = ()) -> None:
        by_tile: dict[str, dict[TileKey, list[LayerRecord]]] = {}
        for manifest in self._manifests.values():
            for layer in manifest.layers:
                by_tile.setdefault(layer.tile.city, {}).setdefault(layer.tile, []).append(layer)
        self._by_tile = by_tile
        self._rebuild_changes(changed_cities)
        self._versions = {}
        for city, tiles in by_tile.items():
            stamps = self._city_changes.get(city, EMPTY).stamps
            for key, layers in tiles.items():
                ids = [layer.layer_id for layer in layers]
                self._versions[key] = tile_version([*ids, f"~{stamps[key]}"] if key in stamps else ids)
        merged: dict[str, dict[TileKey, MergedTile]] = {}
        for tile in self._compactions:
            entry = self._merged_tile(tile)
            if entry is not None:
                merged.setdefault(tile.city, {})[tile] = entry
        self._merged = merged
        self._merged_clean = {city: self._clean(city, tiles) for city, tiles in merged.items()}

    def _clean(self, city: str, merged: Mapping[TileKey, MergedTile]) -> dict[TileKey, MergedTile]:
        """The merged layers of a city that hold no point a later traversal contradicted.

        A merged layer mixes its traversals' points into voxels, so contradicted points cannot be told
        apart in it: a tile contradicted after the start of a traversal it covers is read from its
        traversal layers instead, where the contradicted points are left out, for as long as the
        contradicting traversal stays committed (a new compaction covers it too, and stays unread).
        """
        changes = self._city_changes.get(city)
        if changes is None:
            return dict(merged)
        return {k: m for k, m in merged.items() if not changes.contradicted_after(k, m.layer.start_time_ns)}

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
            bands=manifest.bands,
        )
        ids = manifest.covered_layer_ids
        uncovered = tuple(r for r in layers if r.layer_id not in ids)
        return MergedTile(record, covered, uncovered, manifest.voxel_size_m)

    # ------------------------------------------------------------ changes (local)

    def apply_change(
        self,
        traversal_id: str,
        manifest: TraversalManifest | None,
        changes: TraversalChanges | None = None,
    ) -> list[TileKey]:
        """Record a local commit (a manifest and its changes) or delete (None); call with the lock held.

        Returns the tiles whose version moved.
        """
        self._generation += 1
        before = dict(self._versions)
        previous = self._changes.pop(traversal_id, None)
        if manifest is None:  # a refresh since the store's delete may have dropped it already
            self._manifests.pop(traversal_id, None)
        else:
            self._manifests[traversal_id] = manifest
            if changes is not None:
                self._changes[traversal_id] = changes
        cities = {d.city for d in (previous, changes) if d is not None}
        self._rebuild_index(cities)
        return self._moved_since(before)

    def set_compaction(self, tile: TileKey, manifest: CompactionManifest | None) -> None:
        """Record a committed (or withdrawn) compaction; the city's merged index is replaced."""
        with self.lock:
            self._generation += 1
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
            self._merged_clean = {**self._merged_clean, tile.city: self._clean(tile.city, city)}

    def event(
        self, kind: str, meta: TraversalMeta, tiles: set[TileKey], changes: TraversalChanges | None = None
    ) -> TileEvent:
        """The event of a change just applied, with the tiles' new versions (call with the lock held).

        The versions also cover the tiles the changes name (a change may name a tile it left as is).
        """
        ordered = tuple(sorted(tiles))
        named = [c.tile for c in changes.tiles] if changes is not None else []
        versions = {t: self._versions.get(t, "") for t in (*ordered, *named)}
        return TileEvent(kind, meta.city, meta.traversal_id, ordered, versions, time.time_ns(), changes)

    # ------------------------------------------------------------ snapshots

    def manifest(self, traversal_id: str) -> TraversalManifest | None:
        """The committed manifest of a traversal, if any."""
        with self.lock:
            return self._manifests.get(traversal_id)

    def traversal_changes(self, traversal_id: str) -> TraversalChanges | None:
        """The changes a committed traversal was committed with, if any."""
        with self.lock:
            return self._changes.get(traversal_id)

    def retrieval_index(
        self, city: str, keep_contradicted: bool = False
    ) -> tuple[ByTile, Mapping[TileKey, MergedTile], CityChanges | None]:
        """A consistent snapshot of a readable city's layers, merged layers and changes, by tile.

        Unless `keep_contradicted`, the merged layers are only those that hold no contradicted point
        (see `_clean`) and the changes say which traversal layers' points to leave out; with it, every
        usable merged layer and no changes (nothing is left out).
        """
        with self.lock:
            self.check_city_readable(city)
            if keep_contradicted:
                return self._by_tile.get(city, {}), self._merged.get(city, {}), None
            changes = self._city_changes.get(city)
            return self._by_tile.get(city, {}), self._merged_clean.get(city, {}), changes

    def fetch_index(
        self, city: str
    ) -> tuple[ByTile, Mapping[TileKey, str], Mapping[TileKey, MergedTile], CityChanges | None]:
        """What the differential fetch reads: layers, versions, clean merged layers, changes."""
        with self.lock:
            self.check_city_readable(city)
            changes = self._city_changes.get(city)
            return self._by_tile.get(city, {}), self._versions, self._merged_clean.get(city, {}), changes

    def city_index(self, city: str) -> tuple[ByTile, Mapping[TileKey, str]]:
        """A consistent snapshot of a readable city's layers by tile and of the tile versions."""
        with self.lock:
            self.check_city_readable(city)
            return self._by_tile.get(city, {}), self._versions

    def tile_index(self, city: str) -> tuple[ByTile, Mapping[TileKey, str], Mapping[TileKey, MergedTile]]:
        """One snapshot of a readable city's layers, tile versions and usable merged layers."""
        with self.lock:
            self.check_city_readable(city)
            return self._by_tile.get(city, {}), self._versions, self._merged.get(city, {})

    def tile_detail(self, key: TileKey) -> TileDetail:
        """A tile's layers, version and merged layer.

        Raises:
            NotFound: the city is not served, or the tile holds no layer.
        """
        tiles, versions, merged = self.tile_index(key.city)
        layers = tiles.get(key)
        if not layers:
            raise NotFound("tile", f"tile {key} holds no layer")
        ordered = tuple(sorted(layers, key=lambda r: (r.traversal_id, r.layer_id)))
        return TileDetail(key, versions[key], ordered, merged.get(key))

    def compaction_snapshot(self, city: str) -> tuple[ByTile, Mapping[TileKey, CompactionManifest]]:
        """Layers by tile and compactions, of one city ("" for all)."""
        with self.lock:
            by_tile = {
                k: v for c, tiles in self._by_tile.items() if not city or c == city for k, v in tiles.items()
            }
            compactions = {k: v for k, v in self._compactions.items() if not city or k.city == city}
        return by_tile, compactions

    def referenced_layer_ids(self) -> set[str]:
        """Layers a committed manifest or compaction names."""
        with self.lock:
            layers = {layer.layer_id for m in self._manifests.values() for layer in m.layers}
            return layers | {c.layer_id for c in self._compactions.values()}

    def check_city_readable(self, city: str) -> None:
        """Raise InvalidArgument for a malformed city, NotFound for one this map does not serve."""
        validate_city(city)
        if self.cities is not None:
            if city not in self.cities:
                raise NotFound(
                    "city", f"{city!r} is not served by this map (cities: {', '.join(sorted(self.cities))})"
                )
        elif city not in self._by_tile:
            raise NotFound("city", f"{city!r} has no traversals in this map")

    # ------------------------------------------------------------ queries

    def list_traversals(self, city: str = "") -> list[TraversalManifest]:
        """Committed traversals, optionally of one city, by id."""
        if city:
            validate_city(city)
        with self.lock:
            manifests = list(self._manifests.values())
        return sorted(
            (m for m in manifests if not city or m.meta.city == city), key=lambda m: m.meta.traversal_id
        )

    def get_traversal(self, traversal_id: str) -> TraversalManifest:
        """One committed traversal."""
        validate_id(traversal_id, "traversal_id")
        manifest = self.manifest(traversal_id)
        if manifest is None:
            raise NotFound("traversal_id", f"no committed traversal {traversal_id!r}")
        return manifest

    def compactions(self, city: str = "") -> list[CompactionManifest]:
        """The committed compaction manifests (stale ones included), optionally of one city, by tile."""
        with self.lock:
            found = list(self._compactions.values())
        return sorted((c for c in found if not city or c.tile.city == city), key=lambda c: c.tile)

    def coverage(self, city: str) -> list[TileCoverage]:
        """Per tile of a city: traversals covering it, points, version and latest change."""
        with self.lock:
            tiles, versions = self.city_index(city)
            latest = self._city_changes.get(city, EMPTY).latest
        rows = []
        for key, layers in sorted(tiles.items()):
            change = latest.get(key)
            rows.append(
                TileCoverage(
                    key,
                    len({r.traversal_id for r in layers}),
                    sum(r.point_count for r in layers),
                    versions[key],
                    change.score if change else 0.0,
                    change.last_changed_ns if change else 0,
                )
            )
        return rows

    def changes(
        self, city: str, since_ns: int = 0, min_score: float = 0.0
    ) -> list[tuple[TraversalChanges, TileChange]]:
        """A city's tile changes observed at or after `since_ns` with at least `min_score`, oldest first."""
        return self._city_index(city, since_ns, min_score).changes(since_ns, min_score)

    def confirmed_changes(
        self, city: str, since_ns: int = 0, min_score: float = 0.0
    ) -> list[ConfirmedChange]:
        """The confirmed parts of a city's changes, confirmed at or after `since_ns` (`confirmed_changes`)."""
        return self._city_index(city, since_ns, min_score).confirmed(since_ns, min_score)

    def _city_index(self, city: str, since_ns: int, min_score: float) -> CityChanges:
        check_change_filter(since_ns, min_score)
        with self.lock:
            self.check_city_readable(city)
            return self._city_changes.get(city, EMPTY)

    def change_records(
        self, city: str, tiles: Collection[TileKey], before_ns: int = 0
    ) -> list[TraversalChanges]:
        """The changes documents of a city with a change in `tiles`, observed before `before_ns` (0: any)."""
        if before_ns < 0:
            raise InvalidArgument("before_ns", "must be >= 0")
        if len(tiles) > MAX_RECORD_TILES:
            raise InvalidArgument("tiles", f"at most {MAX_RECORD_TILES} tiles, got {len(tiles)}")
        if any(t.city != city for t in tiles):
            raise InvalidArgument("tiles", f"a tile is not in city {city}")
        return self._city_index(city, 0, 0.0).records(tiles, before_ns)

    def committed_changes(self) -> set[str]:
        """Traversals whose changes document a committed manifest names (kept from garbage collection)."""
        with self.lock:
            return set(self._changes)

    def cities_served(self) -> list[str]:
        """Cities with traversals (or configured)."""
        with self.lock:
            found = set(self._by_tile)
        return sorted(found | set(self.cities or ()))

    def layer_count(self) -> int:
        """Committed layers."""
        with self.lock:
            return sum(len(m.layers) for m in self._manifests.values())

    def tile_version(self, key: TileKey) -> str:
        """Current version of a tile ('' when empty)."""
        with self.lock:
            return self._versions.get(key, "")
