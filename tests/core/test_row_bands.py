"""Row bands: a layer stored by 5 m band of y (x-sorted inside) crops to exactly the rows an x-sorted copy
of it crops to, for squares that miss, cut or cover it; and the band starts survive a subset."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap.mapformat import (
    LayerPoints,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    parse_bands,
)
from priormap.row_bands import (
    band_of_rows,
    band_starts,
    crop_rows,
    is_stored_order,
    kept_band_starts,
    stored_order,
)

TILE = TileKey("PIT", 3, -2)


def _layer(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x0, y0, _, _ = TILE.bounds_m
    xyz = np.c_[rng.uniform(x0, x0 + 50, n), rng.uniform(y0, y0 + 50, n), rng.uniform(0, 3, n)]
    # rows exactly on band edges and tile edges, where a rounding slip would show
    xyz[:10, 1] = y0 + 5.0 * np.arange(10)
    xyz[10:20, 0] = x0 + 5.0 * np.arange(10)
    return xyz.astype(np.float32)


def _rows(xyz: np.ndarray, crop) -> np.ndarray:
    picked = [np.arange(a, b)[m] if m is not None else np.arange(a, b) for a, b, m in crop.segments]
    return xyz[np.concatenate(picked)] if picked else np.zeros((0, 3), np.float32)


def _bbox(xyz: np.ndarray) -> tuple[float, float, float, float]:
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def test_band_order_sorts_by_band_then_x_and_records_where_bands_start() -> None:
    xyz = _layer(5000, 0)
    banded = xyz[stored_order(xyz, TILE.ty)]
    starts = band_starts(banded, TILE.ty)
    assert len(starts) == 11 and starts[0] == 0 and starts[-1] == len(xyz)
    bands = band_of_rows(banded[:, 1], TILE.ty)
    for b in range(10):
        rows = banded[starts[b] : starts[b + 1]]
        assert np.all(bands[starts[b] : starts[b + 1]] == b)
        assert np.all(np.diff(rows[:, 0]) >= 0)
        y0 = TILE.ty * 50.0 + 5 * b
        assert np.all((rows[:, 1] >= y0) & (rows[:, 1] < y0 + 5))
    assert is_stored_order(banded, TILE.ty)
    assert not is_stored_order(xyz[np.argsort(xyz[:, 0], kind="stable")], TILE.ty)


@pytest.mark.parametrize("r", [0.7, 3.0, 5.0, 12.5, 40.0, 80.0])  # 5: edges on rows and bands
def test_a_banded_crop_keeps_exactly_the_rows_of_the_x_sorted_crop(r: float) -> None:
    xyz = _layer(20_000, 1)
    by_x = xyz[np.argsort(xyz[:, 0], kind="stable")]
    banded = xyz[stored_order(xyz, TILE.ty)]
    starts = band_starts(banded, TILE.ty)
    x0, y0, _, _ = TILE.bounds_m
    rng = np.random.default_rng(2)
    centres = [*rng.uniform([x0 - 60, y0 - 60], [x0 + 110, y0 + 110], (40, 2)), (x0 + 25.0, y0 + 20.0 + r)]
    for cx, cy in centres:
        old = crop_rows(by_x, _bbox(by_x), (), TILE.ty, float(cx), float(cy), r)
        new = crop_rows(banded, _bbox(banded), starts, TILE.ty, float(cx), float(cy), r)
        assert new.count == old.count
        want, got = _rows(by_x, old), _rows(banded, new)
        assert np.array_equal(want[np.lexsort(want.T)], got[np.lexsort(got.T)])
        assert len(new.segments) <= 10


def test_band_starts_of_a_subset_and_of_a_manifest_entry() -> None:
    xyz = _layer(3000, 3)
    banded = xyz[stored_order(xyz, TILE.ty)]
    keep = np.random.default_rng(4).random(len(banded)) < 0.4
    assert kept_band_starts(band_starts(banded, TILE.ty), keep) == band_starts(banded[keep], TILE.ty)
    assert kept_band_starts((), keep) == ()
    assert parse_bands(None, 5) == ()
    assert parse_bands([0, 1, 1, 2, 2, 2, 3, 3, 4, 5, 5], 5) == (0, 1, 1, 2, 2, 2, 3, 3, 4, 5, 5)
    for bad in ([0, 1], [1, 1, 1, 2, 2, 2, 3, 3, 4, 5, 5], [0, 2, 1, 2, 2, 2, 3, 3, 4, 5, 5], "0,5"):
        with pytest.raises(InvalidArgument, match="bands"):
            parse_bands(bad, 5)


def test_a_manifest_keeps_band_starts_and_reads_an_old_entry_without_them() -> None:
    points = LayerPoints(
        _layer(400, 5),
        np.full(400, 0.5, np.float16),
        np.zeros((400, 3), np.uint8),
        np.zeros((400, 0), np.float16),
    ).in_stored_order(TILE)
    bands = band_starts(points.xyz_city, TILE.ty)
    meta = TraversalMeta(
        traversal_id="t1", log_id="log1", city="PIT", start_time_ns=1, end_time_ns=2, descriptor_dim=0
    )
    layer = LayerRecord("L1", "t1", "log1", TILE, 400, 1, 2, points.bbox(), 0, bands=bands)
    manifest = TraversalManifest(meta, (layer,), 3, "v1", tiles=(TILE,))
    assert TraversalManifest.from_json(manifest.to_json()).layers[0].bands == bands
    entry = manifest.to_json()
    del entry["layers"][0]["bands"]  # type: ignore[index]
    assert TraversalManifest.from_json(entry).layers[0].bands == ()


def test_a_patch_of_banded_layers_equals_the_patch_of_the_same_layers_sorted_by_x() -> None:
    # An old store (rows by x, no band starts) and a new one answer a query with the same rows.
    from priormap.geometry import SE3
    from priormap.retrieval import PatchQuery, assemble_patch

    rng = np.random.default_rng(6)
    old, new = [], []
    for i, tile in enumerate([TILE, TileKey("PIT", 4, -2), TileKey("PIT", 3, -1)]):
        x0, y0, _, _ = tile.bounds_m
        n = 3000
        xyz = np.c_[rng.uniform(x0, x0 + 50, n), rng.uniform(y0, y0 + 50, n), rng.uniform(0, 3, n)]
        points = LayerPoints(
            xyz.astype(np.float32),
            rng.random(n).astype(np.float16),
            rng.integers(0, 256, (n, 3), dtype=np.uint8),
            rng.standard_normal((n, 8)).astype(np.float16),
        )
        by_x = points.columns()
        order = np.argsort(points.xyz_city[:, 0], kind="stable")
        by_x = {k: v[order] for k, v in by_x.items()}
        banded = points.in_stored_order(tile)
        record = LayerRecord(f"L{i}", f"t{i}", f"log{i}", tile, n, 1, 2, banded.bbox(), 8)
        old.append((record, by_x))
        new.append((replace(record, bands=band_starts(banded.xyz_city, tile.ty)), banded.columns()))
    pose = SE3.from_yaw(0.3, np.array([185.0, -70.0, 0.0]))
    query = PatchQuery(city="PIT", city_T_ego=pose, range_m=24.0, columns=("xyz_ego", "rgb", "descriptor"))
    a, b = assemble_patch(old, query, 8), assemble_patch(new, query, 8)
    assert 0 < a.point_count == b.point_count < 9000
    assert [(p.layer.layer_id, p.point_count) for p in a.layers] == [
        (p.layer.layer_id, p.point_count) for p in b.layers
    ]
    rows_a = np.concatenate([a.columns["xyz_ego"], a.columns["rgb"], a.columns["descriptor"]], axis=1).astype(
        np.float64
    )
    rows_b = np.concatenate([b.columns["xyz_ego"], b.columns["rgb"], b.columns["descriptor"]], axis=1).astype(
        np.float64
    )
    assert np.array_equal(rows_a[np.lexsort(rows_a.T)], rows_b[np.lexsort(rows_b.T)])


@pytest.mark.parametrize("banded", [True, False])
def test_a_crop_keeps_exactly_the_rows_of_the_float64_square_test_in_stored_order(banded: bool) -> None:
    xyz = _layer(20_000, 3)
    rows = xyz[stored_order(xyz, TILE.ty)] if banded else xyz[np.argsort(xyz[:, 0], kind="stable")]
    starts = band_starts(rows, TILE.ty) if banded else ()
    x0, y0, _, _ = TILE.bounds_m
    rng = np.random.default_rng(4)
    centres = rng.uniform([x0 - 60, y0 - 60], [x0 + 110, y0 + 110], (30, 2))
    # squares whose edges fall on rows and on band edges
    edges = [
        (x0 + 5.0, y0 + 25.0, 5.0),
        (x0 + 20.0, y0 + 10.0, 5.0),
        (float(rows[7, 0]), float(rows[7, 1]), 3.0),
    ]
    cases = [(float(cx), float(cy), r) for cx, cy in centres for r in (0.7, 12.5, 51.2)] + edges
    for cx, cy, r in cases:
        crop = crop_rows(rows, _bbox(rows), starts, TILE.ty, cx, cy, r)
        want = np.flatnonzero(
            (np.abs(rows[:, 0].astype(np.float64) - cx) <= r)
            & (np.abs(rows[:, 1].astype(np.float64) - cy) <= r)
        )
        picked = [np.arange(a, b)[m] if m is not None else np.arange(a, b) for a, b, m in crop.segments]
        got = np.concatenate(picked) if picked else np.zeros(0, np.int64)
        assert np.array_equal(got, want), (cx, cy, r)
        assert crop.count == len(want)
