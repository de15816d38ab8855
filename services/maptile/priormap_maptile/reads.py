"""Reads of the map: prior patches around a pose, and the differential tile fetch of caching clients.

Layer columns come from a byte-bounded cache or, in parallel, from the store. Tile selection runs on
a snapshot of the catalog, outside its lock.

Contradicted points (`priormap.changes`) are left out here, right after a layer's columns are read and
before anything is cropped: every column of the layer loses the same rows (the x order stays, its
record's point count becomes the rows kept), so patches, plans and the differential fetch all see
a smaller layer and nothing downstream changes. Only a patch query with `keep_contradicted` keeps
them; the differential fetch never does (a caching vehicle never holds a contradicted point). A
merged layer is never filtered: the catalog offers it only where no point of it was contradicted.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import STORED_COLUMNS, LayerRecord, TileKey
from priormap.retrieval import (
    VOXEL_PATCH_COLUMNS,
    Patch,
    PatchPlan,
    PatchQuery,
    assemble_patch,
    column_layout,
    columns_to_read,
    plan_patch,
    select_layers,
    tiles_in_range,
    voxel_default,
)
from priormap.row_bands import kept_band_starts
from priormap.typing import NDArrayAny
from priormap_maptile.cache import ByteLRU
from priormap_maptile.catalog import Catalog, tile_version
from priormap_maptile.change_index import CityChanges, kept_rows
from priormap_maptile.store import StoreCorrupt

# A differential fetch names the tiles a client holds: a vehicle keeps a few hundred (a 500 m range
# covers 21 x 21 tiles); the work of an answer grows with this list, so it is bounded.
MAX_CACHED_TILES = 65_536


def check_cached_count(count: int) -> None:
    """Raise InvalidArgument when a differential fetch names more cached tiles than allowed."""
    if count > MAX_CACHED_TILES:
        raise InvalidArgument(
            "cached", f"{count} tiles; a differential fetch names at most {MAX_CACHED_TILES}"
        )


@dataclass(frozen=True, eq=False)
class TileData:
    """A whole tile as a caching client receives it: its layers with their columns.

    Attributes:
        key: the tile.
        version: its version (for a merged tile, one that also names the merged layer).
        layers: every committed layer, or for a merged tile its merged layer first, then the
            layers the merged layer does not cover.
        covered: a merged tile's layers that the merged layer stands for (described, not sent).
        voxel_m: a merged tile's voxel edge (0: not merged).
        contradicted_by: the traversals whose contradictions left points out of `layers`, as
            stand-in records without points (a cache must not answer a query that excludes one).
    """

    key: TileKey
    version: str
    layers: tuple[tuple[LayerRecord, Mapping[str, NDArrayAny]], ...]
    covered: tuple[LayerRecord, ...] = ()
    voxel_m: float = 0.0
    contradicted_by: tuple[LayerRecord, ...] = ()


@dataclass(frozen=True, eq=False)
class TileDiff:
    """Answer of a differential fetch (Autoware's semantics, plus versions)."""

    tiles: tuple[TileData, ...]  # new or changed
    remove: tuple[TileKey, ...]  # cached, but out of range or now empty
    unchanged: tuple[TileKey, ...]  # cached and current
    columns: tuple[str, ...]


class MapReader:
    """Patches and tiles of one catalog, through one byte cache and a pool of store readers."""

    def __init__(
        self,
        catalog: Catalog,
        cache: ByteLRU,
        *,
        exclude_window_s: float,
        max_range_m: float,
        read_threads: int,
    ) -> None:
        self.catalog = catalog
        self.store = catalog.store
        self.cache = cache
        self.descriptor_dim = catalog.descriptor_dim
        self.exclude_window_s = exclude_window_s
        self.max_range_m = max_range_m
        self._reader = ThreadPoolExecutor(max_workers=read_threads, thread_name_prefix="maptile-read")

    def close(self) -> None:
        """Stop the reader threads."""
        self._reader.shutdown(wait=True)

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
            tiles, merged, changes = self.catalog.retrieval_index(query.city, query.keep_contradicted)
            selected, excluded, considered = select_layers(tiles, query, merged)
            try:
                columns = self._read_columns([(layer, columns_to_read(layer, query)) for layer in selected])
            except StoreCorrupt:
                if attempt:
                    raise
                self.catalog.refresh()  # another replica replaced or deleted a layer meanwhile
                continue
            read = [(layer, columns[layer.layer_id]) for layer in selected]
            if changes is not None:  # only the contradictions of traversals the query keeps
                changes = changes.seen_by(query, {layer.tile for layer in selected})
            return self._without_contradicted(read, changes), excluded, considered
        raise AssertionError("unreachable")

    def _without_contradicted(
        self, sources: Iterable[tuple[LayerRecord, dict[str, NDArrayAny]]], changes: CityChanges | None
    ) -> list[tuple[LayerRecord, dict[str, NDArrayAny]]]:
        """The layers with the rows a later traversal contradicted left out (a layer left empty too).

        A filtered layer's record says how many rows it kept; its bbox still bounds them.
        """
        out = []
        for layer, cols in sources:
            keep = None if changes is None else self._kept_rows(layer, cols["xyz_city"], changes)
            if keep is None:
                out.append((layer, cols))
                continue
            kept = int(np.count_nonzero(keep))
            if kept:
                filtered = {name: np.compress(keep, value, axis=0) for name, value in cols.items()}
                bands = kept_band_starts(layer.bands, keep)
                out.append((replace(layer, point_count=kept, bands=bands), filtered))
        return out

    def _kept_rows(self, layer: LayerRecord, xyz_city: NDArrayAny, changes: CityChanges) -> NDArrayAny | None:
        """The layer's rows to keep (None: all), cached per layer and state of its tile's contradictions."""
        stamp = changes.stamps.get(layer.tile)
        if stamp is None or layer.is_merged:
            return None
        key = (layer.layer_id, "~kept", stamp)
        cached = self.cache.get(key)
        if cached is None:
            mask = kept_rows(changes, layer, xyz_city)
            cached = np.zeros(0, bool) if mask is None else mask  # empty: every row is kept
            self.cache.put(key, cached)
        return cached if cached.size else None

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
        merged: bool = False,
    ) -> TileDiff:
        """Differential fetch: tiles in range that the client lacks or holds in an old version.

        Args:
            city: city code.
            city_T_ego: the client's pose.
            range_m: L-infinity half width of the area the client keeps.
            cached: tile -> version the client holds.
            columns: stored columns to send (default: all).
            merged: send a compacted tile as its merged layer and the layers it does not cover (with
                the covered layers described, not sent); its version then also names the merged layer.

        Returns:
            New or changed tiles in full, cached tiles to remove, and cached tiles that are current.
        """
        names = _tile_columns(columns)
        probe = self.make_query(city=city, city_T_ego=city_T_ego, range_m=range_m)
        check_cached_count(len(cached))
        for key in cached:
            if key.city != city:
                raise InvalidArgument("cached", f"tile {key} is not in city {city}")
        cx, cy = probe.center_xy
        for attempt in range(2):
            plan, changes = self._tile_plan(city, cx, cy, range_m, merged)
            send = [k for k, tile in sorted(plan.items()) if cached.get(k) != tile.version]
            try:
                data = self._read_columns(
                    [(layer, _stored_of(layer, names)) for k in send for layer in plan[k].layers]
                )
            except StoreCorrupt:
                if attempt:
                    raise
                self.catalog.refresh()  # another replica replaced or deleted a layer meanwhile
                continue
            out = tuple(
                TileData(
                    k,
                    plan[k].version,
                    tuple(
                        self._without_contradicted(
                            (
                                (layer, _with_voxel_defaults(layer, data[layer.layer_id], names))
                                for layer in plan[k].layers
                            ),
                            changes,
                        )
                    ),
                    plan[k].covered,
                    plan[k].voxel_m,
                    () if changes is None else changes.contradicting.get(k, ()),
                )
                for k in send
            )
            unchanged = tuple(sorted(k for k, t in plan.items() if cached.get(k) == t.version))
            remove = tuple(sorted(k for k in cached if k not in plan))
            return TileDiff(out, remove, unchanged, names)
        raise AssertionError("unreachable")

    def _tile_plan(
        self, city: str, cx: float, cy: float, range_m: float, merged: bool
    ) -> tuple[dict[TileKey, _TileContent], CityChanges | None]:
        """What each tile in range is made of, and the changes to apply to it, from one snapshot.

        A merged tile's version also names its merged layer; a tile's version names the commits that
        contradict it, so it moves whenever the points served of it do.
        """
        tiles, versions, merged_tiles, changes = self.catalog.fetch_index(city)
        plan = {}
        for key in tiles_in_range(tiles, city, cx, cy, range_m):
            entry = merged_tiles.get(key) if merged else None
            if entry is None:
                plan[key] = _TileContent(versions[key], tuple(sorted(tiles[key], key=_layer_order)))
                continue
            plan[key] = _TileContent(
                tile_version([versions[key], entry.layer.layer_id]),
                (entry.layer, *sorted(entry.uncovered, key=_layer_order)),
                tuple(sorted(entry.covered, key=_layer_order)),
                entry.voxel_m,
            )
        return plan, changes


@dataclass(frozen=True)
class _TileContent:
    version: str
    layers: tuple[LayerRecord, ...]  # sent with their columns
    covered: tuple[LayerRecord, ...] = ()  # described only: the merged layer (layers[0]) stands for them
    voxel_m: float = 0.0


def _layer_order(layer: LayerRecord) -> tuple[str, str]:
    return layer.traversal_id, layer.layer_id


def _tile_columns(columns: Sequence[str]) -> tuple[str, ...]:
    """The columns a differential fetch sends (default: the stored ones); xyz_city always among them.

    The per-voxel columns (`VOXEL_PATCH_COLUMNS`) come from a merged layer, and for a traversal's own
    layer are filled in as retrieval does (one traversal, its time span).
    """
    names = tuple(columns) or STORED_COLUMNS
    known = STORED_COLUMNS + VOXEL_PATCH_COLUMNS
    unknown = [c for c in names if c not in known]
    if unknown:
        raise InvalidArgument("columns", f"unknown column {unknown[0]!r}; known: {', '.join(known)}")
    if "xyz_city" not in names:
        raise InvalidArgument("columns", "xyz_city is always sent; include it")
    return names


def _stored_of(layer: LayerRecord, names: tuple[str, ...]) -> tuple[str, ...]:
    """The columns of `names` that `layer` stores (a traversal's own layer has no per-voxel ones)."""
    return names if layer.is_merged else tuple(n for n in names if n not in VOXEL_PATCH_COLUMNS)


def _with_voxel_defaults(
    layer: LayerRecord, cols: dict[str, NDArrayAny], names: tuple[str, ...]
) -> dict[str, NDArrayAny]:
    """A layer's columns with the per-voxel columns of `names` that it does not store filled in."""
    missing = [n for n in names if n not in cols]
    if not missing:
        return cols
    rows = int(cols["xyz_city"].shape[0])
    layout = column_layout(0)
    return {**cols, **{n: np.full(rows, voxel_default(layer, n), layout[n][0]) for n in missing}}
