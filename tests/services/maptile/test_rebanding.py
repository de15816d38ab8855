"""Rewriting layers stored before row bands, against real zarr stores: the map answers the same rows,
every layer ends in banded order with its band starts, the old data is retired (not deleted), a
compaction of the old layers stays valid, a traversal re-committed meanwhile is left alone, and the
command line does it and says so."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from priormap.geometry import SE3
from priormap.mapformat import LayerPoints, TileKey, TraversalManifest
from priormap.retrieval import KNOWN_PATCH_COLUMNS
from priormap.row_bands import is_stored_order
from priormap_apps.cli.main import main as cli_main
from priormap_maptile import rebanding
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene

from .conftest import ingest

D = 8
TILES = [TileKey("PIT", tx, ty) for tx in range(-1, 1) for ty in range(-1, 1)]
EVERYTHING = dict(city="PIT", city_T_ego=SE3.identity(), range_m=200.0, columns=KNOWN_PATCH_COLUMNS)


def _as_written_before_bands(store: MapStore, manifest: TraversalManifest) -> TraversalManifest:
    """What the map format stored before bands: every layer's rows by x alone, no band starts."""
    layers = []
    for record in manifest.layers:
        points = LayerPoints.from_columns(store.read_layer_columns(record.layer_id, record.point_count))
        order = np.argsort(points.xyz_city[:, 0], kind="stable")
        columns = (points.xyz_city, points.confidence, points.rgb, points.descriptor)
        old = LayerPoints(*(np.ascontiguousarray(c[order]) for c in columns))
        layer_id = store.new_layer_id()
        store.write_layer(layer_id, record.tile, record.traversal_id, old)
        layers.append(replace(record, layer_id=layer_id, bands=()))
    old_manifest = replace(manifest, layers=tuple(layers))
    store.put_manifest(old_manifest)
    return old_manifest


@pytest.fixture
def old_store(service: MapTileService) -> tuple[MapTileService, list[TraversalManifest]]:
    """Three traversals of four tiles, stored as before bands, in a service that reloaded them."""
    scenes = {t: synthetic_scene(t, 700, D) for t in TILES}
    manifests = []
    for i in range(3):
        meta, layers = synthetic_revisit(i, scenes, city="PIT")
        manifests.append(_as_written_before_bands(service.store, ingest(service, meta, layers)))
    service.refresh()
    return service, manifests


def _rows(service: MapTileService, **query: object) -> np.ndarray:
    """The patch's rows as one sorted float64 table (order-free comparison)."""
    patch = service.get_patch(service.make_query(**{**EVERYTHING, **query}))
    parts = [
        patch.columns[c].astype(np.float64).reshape(patch.point_count, -1) for c in sorted(patch.columns)
    ]
    table = np.concatenate(parts, axis=1)
    return table[np.lexsort(table.T[::-1])]


def test_rewritten_layers_answer_the_same_rows_in_banded_order(old_store, store_path: Path) -> None:
    service, before = old_store
    rows = _rows(service)
    results = service.rewrite_unbanded()
    assert [r.traversal_id for r in results] == sorted(m.meta.traversal_id for m in before)
    assert all(not r.skipped and r.layers == len(TILES) for r in results)
    np.testing.assert_array_equal(_rows(service), rows)
    fresh = MapTileService(MapStore(str(store_path), create=False))
    try:
        np.testing.assert_array_equal(_rows(fresh), rows)
    finally:
        fresh.close()
    for old in before:
        new = service.store.read_manifest(old.meta.traversal_id)
        assert new is not None and new.version == old.version
        for was, now in zip(old.layers, new.layers, strict=True):
            assert (
                now.layer_id != was.layer_id and len(now.bands) == 11 and now.point_count == was.point_count
            )
            xyz = service.store.read_layer_columns(now.layer_id, now.point_count, ("xyz_city",))["xyz_city"]
            assert is_stored_order(xyz, now.tile.ty)
            # the old data stays for reads that chose it, retired so that garbage collection waits
            assert "retired_time_ns" in (service.store.layer_attributes(was.layer_id) or {})
    assert service.rewrite_unbanded() == []


def test_a_compaction_of_the_old_layers_stands_for_the_new_ones(old_store) -> None:
    service, _ = old_store
    service.compact()
    merged = _rows(service)
    service.rewrite_unbanded()
    layers = {(r.traversal_id, r.layer_id) for m in service.list_traversals() for r in m.layers}
    for compaction in service.compactions():
        assert set(compaction.covers) <= layers
    # retrieval still reads the merged layers, not the traversal layers they stand for
    patch = service.get_patch(service.make_query(**EVERYTHING))
    assert patch.layers and all(pl.layer.is_merged for pl in patch.layers)
    np.testing.assert_array_equal(_rows(service), merged)
    assert service.compact() == []  # nothing left to merge


def test_a_traversal_committed_again_meanwhile_is_left_alone(old_store, monkeypatch) -> None:
    service, before = old_store
    store, target = service.store, before[0]
    written: list[str] = []
    rewrite_layer = rebanding._rewrite_layer

    def racing(store_: MapStore, record):  # a re-ingest commits while the rewrite writes its layers
        if record.traversal_id == target.meta.traversal_id and not written:
            store_.put_manifest(replace(target, committed_time_ns=target.committed_time_ns + 1))
        new = rewrite_layer(store_, record)
        written.append(new.layer_id)
        return new

    monkeypatch.setattr(rebanding, "_rewrite_layer", racing)
    results = {r.traversal_id: r for r in rebanding.rewrite_unbanded(store)}
    assert results[target.meta.traversal_id].skipped and results[target.meta.traversal_id].layers == 0
    now = store.read_manifest(target.meta.traversal_id)
    assert now is not None and [r.layer_id for r in now.layers] == [r.layer_id for r in target.layers]
    # the skipped traversal's new layers are gone; the others' are named by their manifests
    named = {r.layer_id for m in store.list_manifests() for r in m.layers}
    assert set(store.list_layer_ids()) >= named
    skipped_new = set(written[: len(TILES)])
    assert not skipped_new & set(store.list_layer_ids())
    assert not any(results[m.meta.traversal_id].skipped for m in before[1:])


def test_the_command_rewrites_once_and_reports_it(old_store, store_path: Path, capsys) -> None:
    _, before = old_store
    root = str(store_path)
    assert cli_main(["migrate", "--store", root, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert sorted(r["traversal_id"] for r in report) == sorted(m.meta.traversal_id for m in before)
    assert all(r["layers"] == len(TILES) and not r["skipped"] for r in report)
    assert cli_main(["migrate", "--store", root]) == 0
    assert "nothing to rewrite" in capsys.readouterr().out
    assert cli_main(["migrate", "--store", str(store_path.parent / "absent")]) == 2
