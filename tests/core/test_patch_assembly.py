"""A patch, assembled in one pass per column (the crop and the ego transform fused), equals the plain
reference: every layer's rows that pass the float64 square test, in layer and stored order, moved by the
transform's documented arithmetic; and a stream's layers, in new arrays or in reused buffers, equal it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from priormap.geometry import SE3
from priormap.mapformat import LayerPoints, LayerRecord, TileKey
from priormap.retrieval import PatchQuery, ScratchColumns, assemble_patch, plan_patch
from priormap.row_bands import band_starts

COLUMNS = ("xyz_ego", "confidence", "rgb", "descriptor", "traversal_count", "first_seen_ns")


def _sources(rng: np.random.Generator) -> list[tuple[LayerRecord, dict[str, np.ndarray]]]:
    sources = []
    for i, (tx, ty) in enumerate([(3, -2), (4, -2), (3, -1), (4, -1), (3, -2)]):
        tile = TileKey("PIT", tx, ty)
        x0, y0, _, _ = tile.bounds_m
        n = int(rng.integers(500, 4000))
        xyz = np.c_[rng.uniform(x0, x0 + 50, n), rng.uniform(y0, y0 + 50, n), rng.uniform(-1, 3, n)]
        xyz[:10, 1] = y0 + 5.0 * np.arange(10)  # rows on band edges
        points = LayerPoints(
            xyz.astype(np.float32),
            rng.random(n).astype(np.float16),
            rng.integers(0, 256, (n, 3), dtype=np.uint8),
            rng.standard_normal((n, 8)).astype(np.float16),
        ).in_stored_order(tile)
        record = LayerRecord(f"L{i}", f"t{i}", f"log{i}", tile, n, 10 * i, 10 * i + 5, points.bbox(), 8)
        cols = points.columns()
        if i % 2:  # a layer written before bands: sorted by x alone
            order = np.argsort(cols["xyz_city"][:, 0], kind="stable")
            sources.append((record, {k: v[order] for k, v in cols.items()}))
        else:
            sources.append((replace(record, bands=band_starts(points.xyz_city, tile.ty)), cols))
    return sources


def _reference(sources, query: PatchQuery) -> dict[str, np.ndarray]:
    cx, cy = query.center_xy
    ego_T_city = query.city_T_ego.inverse()
    r, t = ego_T_city.rotation, ego_T_city.translation
    parts: dict[str, list[np.ndarray]] = {c: [] for c in COLUMNS}
    for layer, cols in sources:
        xyz = cols["xyz_city"]
        keep = (np.abs(xyz[:, 0].astype(np.float64) - cx) <= query.range_m) & (
            np.abs(xyz[:, 1].astype(np.float64) - cy) <= query.range_m
        )
        if not keep.any():  # a layer that contributes nothing adds no rows
            continue
        x, y, z = (xyz[keep, i].astype(np.float64) for i in range(3))
        ego = np.stack([((r[i, 0] * x + r[i, 1] * y) + r[i, 2] * z) + t[i] for i in range(3)], axis=1)
        parts["xyz_ego"].append(ego.astype(np.float32))
        for name in ("confidence", "rgb", "descriptor"):
            parts[name].append(cols[name][keep])
        parts["traversal_count"].append(np.ones(int(keep.sum()), np.uint32))
        parts["first_seen_ns"].append(np.full(int(keep.sum()), layer.start_time_ns, np.int64))
    return {c: np.concatenate(v) for c, v in parts.items()}


def _bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint8)


def test_a_patch_is_the_square_tests_rows_in_order_moved_by_the_documented_arithmetic() -> None:
    rng = np.random.default_rng(11)
    sources = _sources(rng)
    for k in range(12):
        pose = SE3.from_yaw(float(rng.uniform(-3, 3)), np.array([*rng.uniform([150, -100], [250, -1]), 0.4]))
        query = PatchQuery(city="PIT", city_T_ego=pose, range_m=[3.0, 17.5, 60.0][k % 3], columns=COLUMNS)
        want = _reference(sources, query)
        patch = assemble_patch(sources, query, 8)
        assert list(patch.columns) == list(COLUMNS)
        for name in COLUMNS:
            assert patch.columns[name].dtype == want[name].dtype, name
            assert np.array_equal(_bits(patch.columns[name]), _bits(want[name])), (k, name)
        plan = plan_patch(sources, query, 8)
        for scratch in (None, ScratchColumns()):
            streamed = {c: [] for c in COLUMNS}
            for _, cols in plan.iter_layers(scratch):
                for name in COLUMNS:
                    streamed[name].append(cols[name].copy())  # scratch views are overwritten next
            for name in COLUMNS:
                got = np.concatenate(streamed[name]) if streamed[name] else want[name][:0]
                assert np.array_equal(_bits(got), _bits(want[name])), (k, name, scratch is None)
