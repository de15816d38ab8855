"""Tile compaction against real zarr stores: merged layers equal the merge of the layers they stand
for, queries that exclude a covered traversal read the traversal layers, incremental compaction equals
compaction from scratch, a SIGKILL mid-compaction leaves the previous state, and the service's
periodic task serves merged layers (with traversal counts) over gRPC."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from priormap.compaction import VoxelState
from priormap.geometry import SE3
from priormap.mapformat import MERGED_COLUMNS, LayerPoints, TileKey, TraversalMeta
from priormap.retrieval import KNOWN_PATCH_COLUMNS, PatchQuery
from priormap_apps.cli.main import main as cli_main
from priormap_client import MapTileClient
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene
from tests.support.procs import maptile_process, stop_process

from .conftest import ingest

D = 8
TILES = [TileKey("PIT", tx, ty) for tx in range(-1, 2) for ty in range(-1, 2)]
EVERYTHING = dict(city="PIT", city_T_ego=SE3.identity(), range_m=200.0, columns=KNOWN_PATCH_COLUMNS)

Traversal = tuple[TraversalMeta, dict[TileKey, LayerPoints]]


def _with_duplicates(points: LayerPoints) -> LayerPoints:
    """Add a second point, 1 mm away, to 40 voxels: one traversal then puts two points in a voxel."""
    k = 40
    return LayerPoints(
        np.concatenate([points.xyz_city, points.xyz_city[:k] + np.float32(0.001)]),
        np.concatenate([points.confidence, points.confidence[:k]]),
        np.concatenate([points.rgb, 255 - points.rgb[:k]]),
        np.concatenate([points.descriptor, -points.descriptor[:k]]),
    )


def _traversals(first: int, count: int, points: int = 600) -> list[Traversal]:
    scenes = {t: synthetic_scene(t, points, D) for t in TILES}
    out = []
    for i in range(first, first + count):
        meta, layers = synthetic_revisit(i, scenes, city="PIT")
        out.append((meta, {t: _with_duplicates(p) if i == 0 else p for t, p in layers.items()}))
    return out


def _ingest_all(service: MapTileService, traversals: list[Traversal]) -> None:
    for meta, layers in traversals:
        ingest(service, meta, layers)


def reference_voxels(traversals: list[Traversal], tile: TileKey) -> dict[str, np.ndarray]:
    """Brute force: every point of the tile's layers grouped by voxel with numpy's unique, sorted by key."""
    parts = [(meta, layers[tile]) for meta, layers in traversals if tile in layers]
    xyz = np.concatenate([p.xyz_city for _, p in parts])
    source = np.concatenate([np.full(p.point_count, i) for i, (_, p) in enumerate(parts)])
    start = np.concatenate([np.full(p.point_count, m.start_time_ns) for m, p in parts])
    end = np.concatenate([np.full(p.point_count, m.end_time_ns) for m, p in parts])
    keys = np.floor(xyz.astype(np.float64) / 0.2).astype(np.int64)
    voxels, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    counts = np.bincount(inverse)

    def mean(values: np.ndarray) -> np.ndarray:
        v = values.astype(np.float64).reshape(len(values), -1)
        return np.stack([np.bincount(inverse, weights=v[:, j]) / counts for j in range(v.shape[1])], 1)

    pairs = np.unique(np.column_stack([inverse, source]), axis=0)
    first = np.full(len(voxels), np.iinfo(np.int64).max)
    last = np.full(len(voxels), np.iinfo(np.int64).min)
    np.minimum.at(first, inverse, start)
    np.maximum.at(last, inverse, end)
    return {
        "voxel": voxels,
        "merged_points": counts,
        "traversal_count": np.bincount(pairs[:, 0], minlength=len(voxels)),
        "first_seen_ns": first,
        "last_seen_ns": last,
        "xyz_city": mean(xyz),
        "confidence": mean(np.concatenate([p.confidence for _, p in parts]))[:, 0],
        "rgb": mean(np.concatenate([p.rgb for _, p in parts])),
        "descriptor": mean(np.concatenate([p.descriptor for _, p in parts])),
    }


def _by_voxel(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rows sorted by the voxel of their (mean) position, with that voxel as a column."""
    voxel = np.floor(columns["xyz_city"].astype(np.float64) / 0.2).astype(np.int64)
    order = np.lexsort((voxel[:, 2], voxel[:, 1], voxel[:, 0]))
    out = {name: values[order] for name, values in columns.items()}
    out["voxel"] = voxel[order]
    return out


def assert_voxels_match(
    got: dict[str, np.ndarray],
    want: dict[str, np.ndarray],
    rgb_tol: float = 0.5 + 1e-3,
    conf_tol: float = 5e-4,
) -> None:
    """Exact for voxels, counts and times; to float tolerance for the means (rounding to the stored types)."""
    np.testing.assert_array_equal(got["voxel"], want["voxel"])
    for name in ("traversal_count", "first_seen_ns", "last_seen_ns", "merged_points"):
        if name in got:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    np.testing.assert_allclose(got["xyz_city"], want["xyz_city"], atol=1e-5)
    np.testing.assert_allclose(got["confidence"].astype(np.float64), want["confidence"], atol=conf_tol)
    assert np.max(np.abs(got["rgb"].astype(np.float64) - want["rgb"])) <= rgb_tol
    np.testing.assert_allclose(got["descriptor"].astype(np.float64), want["descriptor"], atol=2e-3)


def _patch_by_tile(patch) -> dict[TileKey, dict[str, np.ndarray]]:
    out = {}
    for part in patch.layers:
        rows = slice(part.row_offset, part.row_offset + part.point_count)
        cols = {("xyz_city" if k == "xyz_ego" else k): v[rows] for k, v in patch.columns.items()}
        out[part.layer.tile] = _by_voxel(cols)
    return out


def _same_patch(a, b) -> None:
    assert a.excluded_traversal_ids == b.excluded_traversal_ids
    assert [(p.layer.layer_id, p.row_offset, p.point_count) for p in a.layers] == [
        (p.layer.layer_id, p.row_offset, p.point_count) for p in b.layers
    ]
    assert a.columns.keys() == b.columns.keys()
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name], b.columns[name], err_msg=name)


@pytest.fixture
def traversals() -> list[Traversal]:
    return _traversals(0, 4)


@pytest.fixture
def compacted(service, traversals) -> MapTileService:
    _ingest_all(service, traversals)
    results = service.compact()
    assert [r.tile for r in results] == TILES
    assert {(r.action, r.traversal_count) for r in results} == {("full", 4)}
    return service


@pytest.fixture
def plain(store_path, compacted):
    """A second service over the same store that never reads merged layers."""
    svc = MapTileService(MapStore(str(store_path), create=False), use_merged_layers=False)
    yield svc
    svc.close()


def test_compacted_patch_is_the_merge_of_the_covered_layers(compacted, traversals):
    patch = compacted.get_patch(compacted.make_query(**EVERYTHING))
    ids = tuple(m.traversal_id for m, _ in traversals)
    assert [p.layer.tile for p in patch.layers] == TILES
    assert all(p.layer.covers == ids and p.layer.traversal_id == "" for p in patch.layers)
    assert not patch.merged and patch.excluded_traversal_ids == ()
    got = _patch_by_tile(patch)
    for tile in TILES:
        want = reference_voxels(traversals, tile)
        assert_voxels_match(got[tile], want)
        assert want["traversal_count"].max() == 4 and np.any(want["merged_points"] > want["traversal_count"])
    # The stored weights are the points merged; the mean of each voxel lies in that voxel.
    manifest = compacted.compactions("PIT")[0]
    stored = compacted.store.read_layer_columns(manifest.layer_id, manifest.point_count, MERGED_COLUMNS)
    ref = reference_voxels(traversals, manifest.tile)
    assert_voxels_match(_by_voxel({k: v for k, v in stored.items() if k != "voxel"}), ref)
    np.testing.assert_array_equal(
        np.floor(stored["xyz_city"].astype(np.float64) / 0.2).astype(np.int64), stored["voxel"]
    )


def test_a_cropped_patch_holds_the_voxels_whose_mean_is_in_the_square(compacted, traversals):
    rng = np.random.default_rng(3)
    for _ in range(8):
        cx, cy = rng.uniform(-60, 60, 2)
        r = float(rng.uniform(5, 40))
        pose = SE3.from_yaw(float(rng.uniform(-3, 3)), np.array([cx, cy, 0.0]))
        patch = compacted.get_patch(compacted.make_query(city="PIT", city_T_ego=pose, range_m=r))
        expected = 0
        for tile in TILES:
            xyz = reference_voxels(traversals, tile)["xyz_city"].astype(np.float32).astype(np.float64)
            expected += int(np.count_nonzero((np.abs(xyz[:, 0] - cx) <= r) & (np.abs(xyz[:, 1] - cy) <= r)))
        assert patch.point_count == expected
        assert all(p.layer.is_merged for p in patch.layers)


@pytest.mark.parametrize(
    "rule",
    [
        dict(current_log_id="log-0001"),
        dict(query_time_ns=1_700_000_000_000_000_000 + 2 * 3600 * 10**9 + 100 * 10**9),  # 70 s after trav-2
        dict(exclude_traversal_ids=frozenset({"trav-0003"})),
        dict(layer_policy="largest_k", k=2),
        dict(merge_voxel_m=0.5),
    ],
    ids=["current-log", "time-window", "explicit", "largest-k", "other-voxel-size"],
)
def test_a_query_that_drops_a_covered_traversal_reads_the_traversal_layers(compacted, plain, rule):
    args = dict(city="PIT", city_T_ego=SE3.from_yaw(0.3, np.array([4.0, -7.0, 0.0])), range_m=45.0)
    args.update(rule)
    query = compacted.make_query(**args)
    got = compacted.get_patch(query)
    assert not any(p.layer.is_merged for p in got.layers)
    _same_patch(got, plain.get_patch(query))
    if "layer_policy" not in rule and "merge_voxel_m" not in rule:
        assert len(got.excluded_traversal_ids) == 1


def test_traversals_after_the_compaction_are_read_beside_the_merged_layer(compacted, plain, traversals):
    (meta, layers), *_ = _traversals(4, 1)
    ingest(compacted, meta, layers)
    plain.refresh()
    patch = compacted.get_patch(compacted.make_query(**EVERYTHING))
    for tile in TILES:
        parts = [p for p in patch.layers if p.layer.tile == tile]
        assert [p.layer.is_merged for p in parts] == [True, False]
        assert parts[1].layer.traversal_id == meta.traversal_id
        rows = slice(parts[1].row_offset, parts[1].row_offset + parts[1].point_count)
        assert np.all(patch.columns["traversal_count"][rows] == 1)
        assert np.all(patch.columns["first_seen_ns"][rows] == meta.start_time_ns)
        assert np.all(patch.columns["last_seen_ns"][rows] == meta.end_time_ns)
        raw = plain.get_patch(plain.make_query(**EVERYTHING))
        raw_rows = next(p for p in raw.layers if p.layer.layer_id == parts[1].layer.layer_id)
        np.testing.assert_array_equal(
            patch.columns["xyz_ego"][rows],
            raw.columns["xyz_ego"][raw_rows.row_offset : raw_rows.row_offset + raw_rows.point_count],
        )
    # Excluding only the new traversal still reads the merged layers; excluding a covered one does not.
    without_new = compacted.get_patch(compacted.make_query(**EVERYTHING, current_log_id=meta.log_id))
    assert all(p.layer.is_merged for p in without_new.layers)
    assert without_new.excluded_traversal_ids == (meta.traversal_id,)


def _sorted_merge(patch) -> dict[str, np.ndarray]:
    return _by_voxel({("xyz_city" if k == "xyz_ego" else k): v for k, v in patch.columns.items()})


@pytest.mark.parametrize("exclude_new", [False, True], ids=["with-new-layer", "merged-layers-only"])
def test_a_merge_at_the_voxel_size_equals_the_query_time_merge(compacted, plain, exclude_new):
    (meta, layers), *_ = _traversals(4, 1)
    ingest(compacted, meta, layers)
    plain.refresh()
    # A square on tile borders: compacted tiles hold whole voxels, so both merges see the same points.
    args = dict(
        city="PIT", city_T_ego=SE3.identity(), range_m=50.0, merge_voxel_m=0.2, columns=KNOWN_PATCH_COLUMNS
    )
    if exclude_new:
        args["exclude_traversal_ids"] = frozenset({meta.traversal_id})
    got = compacted.get_patch(compacted.make_query(**args))
    want = plain.get_patch(plain.make_query(**args))
    assert got.merged and want.merged and got.excluded_traversal_ids == want.excluded_traversal_ids
    assert got.point_count == want.point_count > 0
    a, b = _sorted_merge(got), _sorted_merge(want)
    # Both are rounded to the stored types; the compacted one from the merged layer's rounded means.
    assert_voxels_match(a, {k: v.astype(np.float64) for k, v in b.items()}, rgb_tol=1, conf_tol=1e-3)
    assert a["traversal_count"].max() == (4 if exclude_new else 5)


def _merged_columns(service: MapTileService) -> dict[TileKey, dict[str, np.ndarray]]:
    out = {}
    for manifest in service.compactions("PIT"):
        cols = service.store.read_layer_columns(manifest.layer_id, manifest.point_count, MERGED_COLUMNS)
        order = np.lexsort((cols["voxel"][:, 2], cols["voxel"][:, 1], cols["voxel"][:, 0]))
        out[manifest.tile] = {k: v[order] for k, v in cols.items()}
    return out


def test_incremental_compaction_equals_compaction_from_scratch(service):
    first, later = _traversals(0, 2), _traversals(2, 3)
    _ingest_all(service, first)
    service.compact()
    _ingest_all(service, later)
    assert service.compact(min_new_layers=4) == []  # 3 new layers per tile: not worth it yet
    results = service.compact(min_new_layers=3)
    assert {(r.action, r.traversal_count, r.merged_traversals) for r in results} == {("incremental", 5, 3)}
    incremental = _merged_columns(service)
    retired = {m.layer_id for m in service.compactions()}
    assert {(r.action, r.merged_traversals) for r in service.compact(full=True)} == {("full", 5)}
    scratch = _merged_columns(service)
    for tile in TILES:
        a, b = incremental[tile], scratch[tile]
        for name in ("voxel", "traversal_count", "merged_points", "first_seen_ns", "last_seen_ns"):
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        np.testing.assert_allclose(a["acc_xyz_city"], b["acc_xyz_city"], rtol=0, atol=1e-9)
        for name in ("acc_confidence", "acc_rgb", "acc_descriptor"):
            np.testing.assert_allclose(a[name], b[name], rtol=1e-6, atol=1e-6, err_msg=name)
        assert np.max(np.abs(a["rgb"].astype(int) - b["rgb"].astype(int))) <= 1
        np.testing.assert_allclose(a["descriptor"].astype(np.float64), b["descriptor"], atol=1e-3)
        assert_voxels_match(_by_voxel(dict(b)), reference_voxels(first + later, tile))
    # The replaced merged layers are collected; the current ones and every traversal layer stay.
    removed = set(service.garbage_collect(grace_s=0))
    assert retired <= removed
    kept = {m.layer_id for m in service.compactions()} | {
        layer.layer_id for m in service.list_traversals() for layer in m.layers
    }
    assert set(service.store.list_layer_ids()) == kept


def test_a_reingest_or_delete_makes_the_compaction_stale(compacted, plain, traversals):
    meta, layers = traversals[1]
    # Re-ingested over 6 tiles: its layers there are new, and it left the other 3.
    ingest(compacted, meta, {t: p for t, p in layers.items() if t.tx >= 0})
    plain.refresh()
    query = compacted.make_query(**EVERYTHING)
    patch = compacted.get_patch(query)
    assert not any(p.layer.is_merged for p in patch.layers)
    _same_patch(patch, plain.get_patch(query))
    results = compacted.compact(min_new_layers=100)  # a stale tile is redone, whatever the minimum
    assert {(r.tile, r.action, r.traversal_count) for r in results} == {
        (t, "full", 4 if t.tx >= 0 else 3) for t in TILES
    }
    assert all(p.layer.is_merged for p in compacted.get_patch(query).layers)
    for meta, _ in traversals:
        compacted.delete_traversal(meta.traversal_id)
    assert {r.action for r in compacted.compact()} == {"withdrawn"}
    assert compacted.compactions() == [] and compacted.store.list_compactions() == []


def _layer_dirs(store: Path) -> set[str]:
    return {p.name for p in (store / "layers").iterdir()}


def test_sigkill_during_compaction_leaves_the_previous_state(tmp_path):
    store = tmp_path / "map.zarr"
    service = MapTileService(MapStore(str(store), descriptor_dim=D))
    first, later = _traversals(0, 2, points=6000), _traversals(2, 4, points=6000)
    try:
        _ingest_all(service, first)
        service.compact()
        _ingest_all(service, later)
        before = {m.tile: m for m in service.compactions()}
    finally:
        service.close()
    known = _layer_dirs(store)
    proc = subprocess.Popen(
        [sys.executable, "-m", "priormap_apps.cli.main", "compact", "--store", str(store)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not _layer_dirs(store) - known:  # the first merged layer is being written
            assert proc.poll() is None and time.monotonic() < deadline, "compaction ended before the kill"
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        stop_process(proc)
    service = MapTileService(MapStore(str(store), create=False))
    try:
        after = {m.tile: m for m in service.compactions()}
        assert set(after) == set(TILES)
        assert any(after[t] == before[t] for t in TILES), "the kill came after the last tile"
        committed = first + later
        for tile, manifest in after.items():  # each tile: the old merged layer or a complete new one
            covered = set(manifest.covered_traversal_ids)
            assert manifest == before[tile] or len(covered) == 6
            cols = service.store.read_layer_columns(manifest.layer_id, manifest.point_count, MERGED_COLUMNS)
            want = reference_voxels([t for t in committed if t[0].traversal_id in covered], tile)
            assert_voxels_match(_by_voxel({k: v for k, v in cols.items() if k != "voxel"}), want)
        # Queries stay exact: tiles still on the old merged layer read the new traversals beside it.
        patch = service.get_patch(service.make_query(**EVERYTHING))
        got = _patch_by_tile(patch)
        assert sum(p.point_count for p in patch.layers if not p.layer.is_merged) > 0
        assert {t for t in TILES if after[t] == before[t]} == {
            p.layer.tile for p in patch.layers if not p.layer.is_merged
        }
        for tile in TILES:
            if after[tile] != before[tile]:
                assert_voxels_match(got[tile], reference_voxels(committed, tile))
        # Running it again finishes the job; the killed run's partial layer is garbage.
        assert {r.action for r in service.compact()} == {"incremental"}
        service.garbage_collect(grace_s=0)
        kept = {m.layer_id for m in service.compactions()} | {
            layer.layer_id for m in service.list_traversals() for layer in m.layers
        }
        assert set(service.store.list_layer_ids()) == kept
    finally:
        service.close()


def test_the_service_compacts_periodically_and_serves_traversal_counts(tmp_path):
    store = tmp_path / "map.zarr"
    env = {"PRIORMAP_MAPTILE_COMPACT_INTERVAL_S": "0.3", "PRIORMAP_MAPTILE_COMPACT_MIN_NEW_LAYERS": "2"}
    query = PatchQuery(**EVERYTHING)
    MapStore(str(store), descriptor_dim=D).close()
    with (
        maptile_process(store, tmp_path, zenoh=False, env=env) as mp,
        MapTileClient(mp.grpc_target) as client,
    ):
        first, second = _traversals(0, 2)
        client.ingest_traversal(*first)
        time.sleep(1.0)
        assert not any(p.layer.is_merged for p in client.get_patch(query).layers)  # one layer: not yet
        client.ingest_traversal(*second)
        deadline = time.monotonic() + 30
        while True:
            patch = client.get_patch(query)
            if all(p.layer.is_merged for p in patch.layers):
                break
            assert time.monotonic() < deadline, mp.log()
            time.sleep(0.2)
    assert [p.layer.tile for p in patch.layers] == TILES
    assert all(p.layer.covers == ("trav-0000", "trav-0001") for p in patch.layers)
    service = MapTileService(MapStore(str(store), create=False))
    try:
        local = service.get_patch(service.make_query(**EVERYTHING))
    finally:
        service.close()
    for name in KNOWN_PATCH_COLUMNS:
        np.testing.assert_array_equal(patch.columns[name], local.columns[name], err_msg=name)
    assert patch.columns["traversal_count"].max() == 2


def test_compact_command(tmp_path, capsys):
    store = tmp_path / "map.zarr"
    service = MapTileService(MapStore(str(store), descriptor_dim=D))
    try:
        _ingest_all(service, _traversals(0, 2))
    finally:
        service.close()
    assert cli_main(["compact", "--store", str(store), "--city", "PIT", "--tile", "0,1", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["tx"], row["ty"], row["action"], row["traversals"]) == (0, 1, "full", 2)
    assert cli_main(["compact", "--store", str(store)]) == 0
    assert "8 tiles compacted" in capsys.readouterr().out  # tile (0, 1) is covered already
    missing = tmp_path / "none.zarr"
    for argv, field in [
        (["--store", str(missing)], "store"),
        (["--store", str(store), "--min-new-layers", "0"], "min_new_layers"),
        (["--store", str(store), "--tile", "0,1"], "tile"),
        (["--store", str(store), "--city", "PIT", "--tile", "0,x"], "tile"),
        (["--store", str(store), "--city", "pit"], "city"),
    ]:
        assert cli_main(["compact", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"priormap: error: {field}:") and "\n" not in err
    assert not missing.exists()


def test_voxel_state_round_trips_through_its_columns(traversals):
    meta, layers = traversals[0]
    tile = TILES[4]
    state = VoxelState.of_layer(layers[tile].columns(), meta.start_time_ns, meta.end_time_ns)
    again = VoxelState.of_merged_layer(state.to_columns(tile.ty))
    for name in ("voxel", "merged_points", "traversal_count", "first_seen_ns", "last_seen_ns"):
        a, b = getattr(state, name), getattr(again, name)
        order_a = np.lexsort(state.voxel.T[::-1])
        order_b = np.lexsort(again.voxel.T[::-1])
        np.testing.assert_array_equal(a[order_a], b[order_b], err_msg=name)
