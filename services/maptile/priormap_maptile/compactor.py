"""Compaction: per tile, one merged layer of 0.2 m voxels over its traversals, kept current.

A tile is committed on its own, atomically (`MapStore.put_compaction`); the traversal layers stay the
source of truth, and a merged layer that no longer matches them (a re-ingest or a delete) is stale
and no longer read.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from priormap.compaction import VoxelState, merge_layers
from priormap.errors import InvalidArgument
from priormap.mapformat import (
    ACCUMULATOR_COLUMNS,
    VOXEL_COLUMNS,
    VOXEL_SIZE_M,
    CompactionManifest,
    LayerRecord,
    TileKey,
    validate_city,
)
from priormap.row_bands import band_starts
from priormap.typing import NDArrayAny
from priormap_maptile.cache import ByteLRU
from priormap_maptile.catalog import Catalog, covered_layers
from priormap_maptile.layer_data import delete_layer_data, retire_layers
from priormap_maptile.store import StoreCorrupt

log = logging.getLogger(__name__)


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


class TileCompactor:
    """Writes and commits merged layers for the tiles of one catalog, one compaction at a time."""

    def __init__(self, catalog: Catalog, cache: ByteLRU) -> None:
        self.catalog = catalog
        self.store = catalog.store
        self.cache = cache
        self._lock = catalog.lock
        self._compacting: set[str] = set()  # merged layers being written (kept from garbage collection)
        self._compact_lock = threading.Lock()  # one compaction at a time; close waits for it
        self._closing = False

    def close(self) -> None:
        """Stop after the tile being compacted, if any."""
        self._closing = True
        with self._compact_lock:
            pass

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

    def _compaction_jobs(
        self, city: str, min_new_layers: int, full: bool, only: frozenset[TileKey] | None
    ) -> list[_CompactionJob]:
        """The tiles to compact and what to merge, from a snapshot of the catalog."""
        by_tile, compactions = self.catalog.compaction_snapshot(city)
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
            self._commit(job.tile, None)
            if job.previous is not None:
                retire_layers(self.store, self.cache, [job.previous.layer_id])
            return CompactionResult(job.tile, "withdrawn", 0, 0, 0, time.perf_counter() - start)
        state = merge_layers(self._base_state(job.base), self._layer_inputs(job.new_layers))
        columns = state.to_columns(job.tile.ty)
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
                bands=band_starts(xyz, job.tile.ty),
            )
            self.store.put_compaction(manifest)  # the commit point
        except BaseException:
            with self._lock:
                self._compacting.discard(layer_id)
            delete_layer_data(self.store, layer_id)
            raise
        self._commit(job.tile, manifest, layer_id)
        if job.previous is not None:
            retire_layers(self.store, self.cache, [job.previous.layer_id])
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

    def _commit(self, tile: TileKey, manifest: CompactionManifest | None, written: str = "") -> None:
        """Record a committed (or withdrawn) merged layer; `written` is no longer in progress."""
        with self._lock:
            self._compacting.discard(written)
            self.catalog.set_compaction(tile, manifest)

    def in_progress(self) -> set[str]:
        """Merged layers being written (kept from garbage collection)."""
        with self._lock:
            return set(self._compacting)
