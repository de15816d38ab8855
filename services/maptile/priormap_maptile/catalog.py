"""The map-tile service's catalog: what is committed (traversals and compactions), indexed by tile.

The index is replaced as a whole on every change, never mutated, so references taken under the lock
stay consistent while a caller works on them without it.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from priormap.errors import NotFound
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
from priormap_maptile.store import MapStore

ByTile = Mapping[TileKey, Sequence[LayerRecord]]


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
        self._stamped: dict[str, tuple[str, TraversalManifest]] = {}  # as last listed: (stamp, manifest)
        self._generation = 0  # bumped by every local commit, delete and compaction (see refresh)
        self._by_tile: dict[str, dict[TileKey, list[LayerRecord]]] = {}
        self._versions: dict[TileKey, str] = {}
        self._compactions: dict[TileKey, CompactionManifest] = {}  # committed, stale ones included
        self._merged: dict[str, dict[TileKey, MergedTile]] = {}  # the usable ones, by city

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

    def _list_store(self) -> tuple[dict[str, TraversalManifest], dict[TileKey, CompactionManifest]]:
        """The store's manifests, reading only those whose stamp moved since the last listing.

        A manifest replaced between the listing and its read is read new with the old stamp, so the
        next refresh reads it once more: the catalog converges and never keeps a stale manifest.
        """
        known = self._stamped
        stamped: dict[str, tuple[str, TraversalManifest]] = {}
        for traversal_id, stamp in self.store.manifest_stamps().items():
            held = known.get(traversal_id)
            if held is not None and held[0] == stamp:
                stamped[traversal_id] = held
                continue
            manifest = self.store.read_manifest(traversal_id)
            if manifest is not None:  # None: deleted since the listing
                stamped[traversal_id] = (stamp, manifest)
        self._stamped = stamped
        manifests = {m.meta.traversal_id: m for _, m in stamped.values()}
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

    # ------------------------------------------------------------ changes (local)

    def apply_change(self, traversal_id: str, manifest: TraversalManifest | None) -> None:
        """Record a local commit (a manifest) or delete (None); call with the lock held."""
        self._generation += 1
        if manifest is None:
            del self._manifests[traversal_id]
        else:
            self._manifests[traversal_id] = manifest
        self._rebuild_index()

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

    def event(self, kind: str, meta: TraversalMeta, tiles: set[TileKey]) -> TileEvent:
        """The event of a change just applied, with the tiles' new versions (call with the lock held)."""
        ordered = tuple(sorted(tiles))
        versions = {t: self._versions.get(t, "") for t in ordered}
        return TileEvent(kind, meta.city, meta.traversal_id, ordered, versions, time.time_ns())

    # ------------------------------------------------------------ snapshots

    def manifest(self, traversal_id: str) -> TraversalManifest | None:
        """The committed manifest of a traversal, if any."""
        with self.lock:
            return self._manifests.get(traversal_id)

    def retrieval_index(self, city: str) -> tuple[ByTile, Mapping[TileKey, MergedTile]]:
        """A consistent snapshot of a readable city's layers and merged layers by tile."""
        with self.lock:
            self.check_city_readable(city)
            return self._by_tile.get(city, {}), self._merged.get(city, {})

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
        """Per tile of a city: traversals covering it, points and version."""
        tiles, versions = self.city_index(city)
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
