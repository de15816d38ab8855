"""Retrieval against a brute-force numpy reference: random poses with yaw, tile borders, negative
coordinates, exclusion and layer policies; the comparison is exact."""

from __future__ import annotations

import math

import numpy as np
import pytest

from priormap.geometry import SE3
from priormap.mapformat import LayerPoints, TileKey, TraversalMeta
from priormap.retrieval import PatchQuery
from priormap_maptile.service import MapTileService
from priormap_maptile.synthetic import synthetic_tile_layer

from .conftest import ingest

D = 8
HOUR_NS = 3600 * 10**9
T0 = 1_700_000_000 * 10**9


def _with_border_points(tile: TileKey, points: LayerPoints, rng: np.random.Generator) -> LayerPoints:
    """Add points exactly on the tile's lower borders and on round coordinates a query can hit."""
    x0, y0, _, _ = tile.bounds_m
    extra = np.array(
        [
            [x0, y0, 0.0],
            [x0, y0 + 25.0, 1.0],
            [x0 + 25.0, y0, 2.0],
            [x0 + 10.0, y0 + 10.0, 0.5],
            [x0 + 49.75, y0 + 49.75, 0.0],
        ],
        dtype=np.float32,
    )
    k = len(extra)
    return LayerPoints(
        np.concatenate([points.xyz_city, extra]),
        np.concatenate([points.confidence, np.full(k, 0.75, np.float16)]),
        np.concatenate([points.rgb, rng.integers(0, 256, (k, 3), dtype=np.uint8)]),
        np.concatenate([points.descriptor, rng.standard_normal((k, D)).astype(np.float16)]),
    )


@pytest.fixture
def world(service: MapTileService) -> dict[str, tuple[TraversalMeta, dict[TileKey, LayerPoints]]]:
    """Six traversals over tiles around the origin (negative coordinates included), uneven coverage."""
    rng = np.random.default_rng(7)
    all_tiles = [TileKey("PIT", tx, ty) for tx in range(-3, 3) for ty in range(-3, 3)]
    traversals = {}
    for i in range(6):
        start = T0 + i * HOUR_NS if i != 5 else T0 + 60 * 10**9  # traversal 5: one minute after 0
        meta = TraversalMeta(f"trav-{i}", f"log-{i % 5}", "PIT", start, start + 20 * 10**9, descriptor_dim=D)
        tiles = [t for t in all_tiles if rng.random() < 0.7]
        layers = {
            t: _with_border_points(t, synthetic_tile_layer(t, int(rng.integers(50, 400)), D, rng), rng)
            for t in tiles
        }
        ingest(service, meta, layers)
        traversals[meta.traversal_id] = (meta, layers)
    return traversals


def reference_patch(traversals, query: PatchQuery) -> dict[str, np.ndarray]:
    """Brute force: every point of every allowed layer, masked, transformed; rows sorted."""
    cx, cy = float(query.city_T_ego.translation[0]), float(query.city_T_ego.translation[1])
    ego_T_city = query.city_T_ego.inverse()
    r, t = ego_T_city.rotation, ego_T_city.translation
    per_layer = []
    for meta, layers in traversals.values():
        if meta.traversal_id in query.exclude_traversal_ids or meta.log_id == query.current_log_id:
            continue
        if query.query_time_ns:
            gap = max(meta.start_time_ns - query.query_time_ns, query.query_time_ns - meta.end_time_ns, 0)
            if gap <= query.exclude_window_s * 1e9:
                continue
        for tile, pts in layers.items():
            x = pts.xyz_city[:, 0].astype(np.float64)
            y = pts.xyz_city[:, 1].astype(np.float64)
            mask = (np.abs(x - cx) <= query.range_m) & (np.abs(y - cy) <= query.range_m)
            per_layer.append((tile, meta.traversal_id, len(pts.xyz_city), pts, mask))
    if query.layer_policy == "largest_k":
        by_tile = {}
        for item in per_layer:
            by_tile.setdefault(item[0], []).append(item)
        per_layer = [
            it
            for items in by_tile.values()
            for it in sorted(items, key=lambda it: (-it[2], it[1]))[: query.k]
        ]
    rows = {"xyz_ego": [], "confidence": [], "rgb": [], "descriptor": []}
    for _tile, _tid, _n, pts, mask in per_layer:
        p = pts.xyz_city[mask].astype(np.float64)
        ego = np.empty((len(p), 3), np.float32)
        for i in range(3):
            ego[:, i] = ((r[i, 0] * p[:, 0] + r[i, 1] * p[:, 1]) + r[i, 2] * p[:, 2]) + t[i]
        rows["xyz_ego"].append(ego)
        rows["confidence"].append(pts.confidence[mask])
        rows["rgb"].append(pts.rgb[mask])
        rows["descriptor"].append(pts.descriptor[mask])
    return {k: np.concatenate(v) if v else np.empty((0,)) for k, v in rows.items()}


def _sorted_rows(cols: dict[str, np.ndarray]) -> np.ndarray:
    """All columns of each point as one byte row, sorted: compares multisets of points exactly."""
    n = len(cols["xyz_ego"])
    if n == 0:
        return np.empty((0,), dtype="V1")
    parts = [
        np.ascontiguousarray(cols[c]).reshape(n, -1).view(np.uint8).reshape(n, -1)
        for c in ("xyz_ego", "confidence", "rgb", "descriptor")
    ]
    rows = np.ascontiguousarray(np.concatenate(parts, axis=1))
    return np.sort(rows.view(f"V{rows.shape[1]}").ravel())


def _random_query(rng: np.random.Generator, service: MapTileService, **overrides) -> PatchQuery:
    cx, cy = rng.uniform(-150, 150, 2)
    if rng.random() < 0.3:  # on a tile border
        cx = 50.0 * round(cx / 50.0)
    if rng.random() < 0.3:
        cy = 50.0 * round(cy / 50.0)
    yaw = rng.uniform(-math.pi, math.pi)
    pose = SE3.from_yaw(yaw, np.array([cx, cy, rng.uniform(-2, 2)]))
    r = float(rng.choice([10.0, 25.0, 50.0, 51.2, rng.uniform(1, 120)]))
    args = dict(city="PIT", city_T_ego=pose, range_m=r)
    args.update(overrides)
    return service.make_query(**args)


def test_patch_matches_brute_force_over_random_poses(service, world):
    rng = np.random.default_rng(0)
    nonempty = 0
    for _ in range(60):
        query = _random_query(rng, service)
        patch = service.get_patch(query)
        ref = reference_patch(world, query)
        assert patch.point_count == len(ref["xyz_ego"])
        assert np.array_equal(_sorted_rows(patch.columns), _sorted_rows(ref))
        nonempty += patch.point_count > 0
        # Layer bookkeeping covers every row exactly once.
        assert sum(pl.point_count for pl in patch.layers) == patch.point_count
    assert nonempty > 40


def test_border_points_are_inside_at_exact_range(service, world):
    # Points sit exactly at x = 0 and y = 0 (lower borders of tile (0, 0)); a query centred at
    # (-50, -50) with R = 50 reaches them exactly: |0 - (-50)| = 50 <= 50.
    pose = SE3.from_yaw(0.3, np.array([-50.0, -50.0, 0.0]))
    query = service.make_query(city="PIT", city_T_ego=pose, range_m=50.0)
    patch = service.get_patch(query)
    ref = reference_patch(world, query)
    assert np.array_equal(_sorted_rows(patch.columns), _sorted_rows(ref))
    city = SE3.from_yaw(0.3, np.array([-50.0, -50.0, 0.0])).transform_points(patch.columns["xyz_ego"])
    assert np.any(np.all(np.isclose(city[:, :2], [0.0, 0.0], atol=1e-4), axis=1))


@pytest.mark.parametrize("k", [1, 2])
def test_largest_k_policy(service, world, k):
    rng = np.random.default_rng(1)
    for _ in range(15):
        query = _random_query(rng, service, layer_policy="largest_k", k=k)
        patch = service.get_patch(query)
        assert np.array_equal(_sorted_rows(patch.columns), _sorted_rows(reference_patch(world, query)))
        per_tile = {}
        for pl in patch.layers:
            per_tile.setdefault(pl.layer.tile, set()).add(pl.layer.traversal_id)
        assert all(len(v) <= k for v in per_tile.values())


def test_exclusion_of_current_log_window_and_list(service, world):
    pose = SE3.from_yaw(1.0, np.array([0.0, 0.0, 0.0]))
    base = dict(city="PIT", city_T_ego=pose, range_m=150.0)
    everything = service.get_patch(service.make_query(**base))
    assert {pl.layer.traversal_id for pl in everything.layers} == set(world)
    # Query during traversal 0: trav-0 (same time) and trav-5 (60 s later) fall in the 120 s window.
    during = service.get_patch(service.make_query(**base, query_time_ns=T0 + 10 * 10**9))
    assert set(during.excluded_traversal_ids) == {"trav-0", "trav-5"}
    assert {pl.layer.traversal_id for pl in during.layers} == set(world) - {"trav-0", "trav-5"}
    # A 10 s window keeps trav-5 (it starts 50 s after the query time).
    narrow = service.get_patch(
        service.make_query(**base, query_time_ns=T0 + 10 * 10**9, exclude_window_s=10.0)
    )
    assert "trav-5" not in narrow.excluded_traversal_ids
    # Current log: log-0 covers trav-0 and trav-5 (i % 5).
    by_log = service.get_patch(service.make_query(**base, current_log_id="log-0"))
    assert set(by_log.excluded_traversal_ids) == {"trav-0", "trav-5"}
    explicit = service.get_patch(service.make_query(**base, exclude_traversal_ids=frozenset({"trav-2"})))
    assert explicit.excluded_traversal_ids == ("trav-2",)
    for q in (during, narrow, by_log, explicit):
        assert q.point_count < everything.point_count


def test_column_selection_reads_only_what_is_asked(service, world):
    pose = SE3.from_yaw(0.0, np.array([10.0, -20.0, 0.0]))
    service.cache.clear()
    patch = service.get_patch(
        service.make_query(city="PIT", city_T_ego=pose, range_m=40.0, columns=("xyz_ego", "rgb"))
    )
    assert set(patch.columns) == {"xyz_ego", "rgb"}
    assert all(key[1] != "descriptor" for key in service.cache._entries)
    full = service.get_patch(service.make_query(city="PIT", city_T_ego=pose, range_m=40.0))
    assert np.array_equal(full.columns["rgb"], patch.columns["rgb"])
    assert np.array_equal(full.columns["xyz_ego"], patch.columns["xyz_ego"])


def test_merge_into_voxels_matches_reference(service, world):
    pose = SE3.from_yaw(0.4, np.array([5.0, 5.0, 0.0]))
    query = service.make_query(city="PIT", city_T_ego=pose, range_m=30.0, merge_voxel_m=0.2)
    merged = service.get_patch(query)
    assert merged.merged and not merged.layers
    # Reference: every stored point in the square (city frame), grouped with numpy's unique.
    pts = [p for _m, layers in world.values() for p in layers.values()]
    xyz = np.concatenate([p.xyz_city for p in pts])
    conf = np.concatenate([p.confidence for p in pts]).astype(np.float64)
    desc = np.concatenate([p.descriptor for p in pts]).astype(np.float64)
    inside = (np.abs(xyz[:, 0].astype(np.float64) - 5.0) <= 30.0) & (
        np.abs(xyz[:, 1].astype(np.float64) - 5.0) <= 30.0
    )
    xyz, conf, desc = xyz[inside], conf[inside], desc[inside]
    keys = np.floor(xyz.astype(np.float64) / 0.2).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    assert merged.point_count == len(uniq) < len(xyz)  # layers overlap: voxels merge points
    counts = np.bincount(inverse)
    order = np.lexsort((uniq[:, 2], uniq[:, 1], uniq[:, 0]))  # the merged rows' order
    conf_ref = (np.bincount(inverse, weights=conf) / counts)[order]
    np.testing.assert_allclose(merged.columns["confidence"].astype(np.float64), conf_ref, atol=1e-3)
    mean_xyz = np.stack(
        [np.bincount(inverse, weights=xyz[:, i].astype(np.float64)) / counts for i in range(3)], 1
    )
    np.testing.assert_allclose(pose.transform_points(merged.columns["xyz_ego"]), mean_xyz[order], atol=1e-4)
    desc_ref = np.stack([np.bincount(inverse, weights=desc[:, j]) / counts for j in range(D)], 1)[order]
    np.testing.assert_allclose(merged.columns["descriptor"].astype(np.float64), desc_ref, atol=2e-3)


def test_invalid_queries_name_the_field(service, world):
    from priormap.errors import InvalidArgument, NotFound

    pose = SE3.identity()
    for kwargs, name in [
        (dict(range_m=-1.0), "range_m"),
        (dict(range_m=float("nan")), "range_m"),
        (dict(range_m=1e6), "range_m"),
        (dict(columns=("xyz_ego", "intensity")), "columns"),
        (dict(layer_policy="largest_k", k=0), "k"),
        (dict(merge_voxel_m=-0.2), "merge_voxel_m"),
    ]:
        args = dict(city="PIT", city_T_ego=pose, range_m=10.0)
        args.update(kwargs)
        with pytest.raises(InvalidArgument) as err:
            service.make_query(**args)
        assert err.value.field == name
    with pytest.raises(NotFound) as nf:
        service.get_patch(service.make_query(city="ATX", city_T_ego=pose, range_m=10.0))
    assert nf.value.field == "city"
    bad = np.eye(3)
    bad[0, 1] = 0.3
    with pytest.raises(InvalidArgument) as rot:
        SE3(bad, np.zeros(3), "city_T_ego")
    assert rot.value.field == "city_T_ego.rotation"
