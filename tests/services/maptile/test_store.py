"""The zarr layout: standard arrays any zarr reader opens, the raw-chunk fast path, corruption checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from priormap.errors import FailedPrecondition, NotFound
from priormap.mapformat import TileKey
from priormap_maptile.store import MapStore, StoreCorrupt
from priormap_maptile.synthetic import synthetic_tile_layer


def test_layers_are_plain_zarr_arrays(tmp_path):
    store = MapStore(str(tmp_path / "m.zarr"), descriptor_dim=16)
    tile = TileKey("PIT", -2, 3)
    points = synthetic_tile_layer(tile, 777, 16, np.random.default_rng(0)).in_stored_order(tile)
    layer_id = store.new_layer_id()
    store.write_layer(layer_id, tile, "t", points)
    fast = store.read_layer_columns(layer_id, 777)
    group = zarr.open_group(str(tmp_path / "m.zarr"), mode="r")
    assert group.attrs["descriptor_dim"] == 16
    for name, values in points.columns().items():
        via_zarr = group[f"layers/{layer_id}/{name}"][...]
        assert via_zarr.dtype == values.dtype and np.array_equal(via_zarr, values)
        assert np.array_equal(fast[name], values)


def test_all_zero_columns_round_trip(tmp_path):
    store = MapStore(str(tmp_path / "m.zarr"), descriptor_dim=0)
    tile = TileKey("PIT", 0, 0)
    points = synthetic_tile_layer(tile, 50, 0, np.random.default_rng(0))
    points = type(points)(points.xyz_city, points.confidence, np.zeros_like(points.rgb), points.descriptor)
    layer_id = store.new_layer_id()
    store.write_layer(layer_id, tile, "t", points)
    cols = store.read_layer_columns(layer_id, 50)
    assert cols["descriptor"].shape == (50, 0) and not cols["rgb"].any()


def test_truncated_chunk_is_reported_not_misread(tmp_path):
    store = MapStore(str(tmp_path / "m.zarr"), descriptor_dim=4)
    tile = TileKey("PIT", 0, 0)
    layer_id = store.new_layer_id()
    store.write_layer(layer_id, tile, "t", synthetic_tile_layer(tile, 100, 4, np.random.default_rng(0)))
    chunk = tmp_path / "m.zarr" / "layers" / layer_id / "xyz_city" / "c" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:-5])
    with pytest.raises(StoreCorrupt) as err:
        store.read_layer_columns(layer_id, 100)
    assert "xyz_city" in err.value.field
    with pytest.raises(StoreCorrupt):
        store.read_layer_columns(layer_id, 99)  # catalog and array disagree


def test_opening_a_missing_or_foreign_store_fails_clearly(tmp_path):
    with pytest.raises(NotFound):
        MapStore(str(tmp_path / "absent"), create=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}))
    with pytest.raises(FailedPrecondition):
        MapStore(str(foreign))
