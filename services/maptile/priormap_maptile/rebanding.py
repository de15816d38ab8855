"""Rewrite traversal layers stored before row bands in banded order (`priormap.row_bands`).

A layer written before bands is sorted by x alone and its manifest entry has no band starts: it reads
correctly, by the slower crop. `rewrite_unbanded` writes each such layer again under a new id, its rows
in stored order, and then, per traversal:

1. marks the old layers retired (still named, so garbage collection keeps them; once unnamed it waits
   its grace period from now, for reads that chose them before the switch);
2. replaces the traversal's manifest in one atomic put, with its `version` kept (the traversal's
   changes document stays attached) — unless the manifest moved since it was read, when the new layers
   are deleted and the traversal is left for the next run;
3. points each compaction that merged an old layer at the new one (the same points).

Between 2 and 3 such a compaction is stale and retrieval reads the traversal layers instead: slower,
never wrong. Like `compact`, it works on the store beside running services, which see the result on
their next catalog reload. Merged layers written before bands are rewritten by `compact --full`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from priormap.mapformat import LayerPoints, LayerRecord, TraversalManifest
from priormap.row_bands import band_starts
from priormap_maptile.layer_data import delete_layer_data
from priormap_maptile.store import MapStore


@dataclass(frozen=True)
class RebandResult:
    """What one traversal's rewrite did.

    Attributes:
        traversal_id: the traversal.
        layers: its layers rewritten in banded order (0 when it had none to rewrite).
        points: their rows.
        renamed: old layer id -> new layer id.
        skipped: the manifest moved while its layers were written; nothing of it changed.
        seconds: wall time.
    """

    traversal_id: str
    layers: int
    points: int
    renamed: dict[str, str]
    skipped: bool
    seconds: float


def unbanded_layers(manifest: TraversalManifest) -> list[LayerRecord]:
    """The manifest's layers stored before bands (no band starts; empty layers need none)."""
    return [r for r in manifest.layers if not r.bands and r.point_count > 0]


def rewrite_unbanded(store: MapStore, city: str = "") -> list[RebandResult]:
    """Rewrite every traversal layer without band starts (of `city`, or of every city); see the module."""
    results = []
    renamed: dict[str, str] = {}
    for manifest in sorted(store.list_manifests(), key=lambda m: m.meta.traversal_id):
        if (city and manifest.meta.city != city) or not unbanded_layers(manifest):
            continue
        result = _rewrite_traversal(store, manifest)
        renamed.update(result.renamed)
        results.append(result)
    if renamed:
        _rename_covers(store, renamed)
    return results


def _rewrite_traversal(store: MapStore, manifest: TraversalManifest) -> RebandResult:
    """One traversal: new banded layers, then the manifest switch (or nothing, if it moved)."""
    start = time.perf_counter()
    traversal_id = manifest.meta.traversal_id
    records = {r.layer_id: _rewrite_layer(store, r) for r in unbanded_layers(manifest)}
    current = store.read_manifest(traversal_id)
    if current is None or current.to_json() != manifest.to_json():
        for record in records.values():
            delete_layer_data(store, record.layer_id)
        return RebandResult(traversal_id, 0, 0, {}, True, time.perf_counter() - start)
    now_ns = time.time_ns()
    for old_id in records:
        store.mark_layer_retired(old_id, now_ns)
    layers = tuple(records.get(r.layer_id, r) for r in manifest.layers)
    store.put_manifest(dataclasses.replace(manifest, layers=layers))
    return RebandResult(
        traversal_id,
        len(records),
        sum(r.point_count for r in records.values()),
        {old: new.layer_id for old, new in records.items()},
        False,
        time.perf_counter() - start,
    )


def _rewrite_layer(store: MapStore, record: LayerRecord) -> LayerRecord:
    """The layer's rows written again in stored order under a new id (not yet named by any manifest)."""
    points = LayerPoints.from_columns(store.read_layer_columns(record.layer_id, record.point_count))
    points = points.in_stored_order(record.tile)
    layer_id = store.new_layer_id()
    store.write_layer(layer_id, record.tile, record.traversal_id, points)
    return dataclasses.replace(record, layer_id=layer_id, bands=band_starts(points.xyz_city, record.tile.ty))


def _rename_covers(store: MapStore, renamed: dict[str, str]) -> None:
    """Point every compaction that merged a renamed layer at its new id."""
    for compaction in store.list_compactions():
        covers = tuple(sorted((t, renamed.get(layer, layer)) for t, layer in compaction.covers))
        if covers != compaction.covers:
            store.put_compaction(dataclasses.replace(compaction, covers=covers))
