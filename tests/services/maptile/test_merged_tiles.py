"""Compacted tiles in the differential fetch and the vehicle tile cache, on a real map-tile process that
compacts by itself: a merged cache holds a tile's voxels instead of every traversal's points, answers
what the service answers, follows new compactions, and refuses a query that needs a merged-away layer."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from priormap.errors import FailedPrecondition
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap_client import MapTileClient, TileCache
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene
from tests.support.procs import MapTileProcess, maptile_process

D = 8
TILES = [TileKey("PIT", tx, ty) for tx in range(-1, 1) for ty in range(-1, 1)]
TRAVERSALS = 5
COLUMNS = ("xyz_ego", "confidence", "rgb", "descriptor")
POSE = SE3.from_yaw(0.3, np.array([-5.0, 4.0, 0.0]))


def _ingest(client: MapTileClient, first: int, count: int) -> None:
    scenes = {t: synthetic_scene(t, 2000, D) for t in TILES}
    for i in range(first, first + count):
        client.ingest_traversal(*synthetic_revisit(i, scenes, city="PIT"))


def _wait_until_merged(client: MapTileClient, mp: MapTileProcess, traversals: int) -> None:
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=200.0)
    deadline = time.monotonic() + 30
    while True:
        layers = client.get_patch(query).layers
        if all(p.layer.is_merged and len(p.layer.covers) == traversals for p in layers):
            return
        assert time.monotonic() < deadline, mp.log()
        time.sleep(0.2)


@pytest.fixture(scope="module")
def compacting(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[MapTileProcess, MapTileClient]]:
    root = tmp_path_factory.mktemp("merged-tiles")
    MapStore(str(root / "map.zarr"), descriptor_dim=D).close()
    env = {"PRIORMAP_MAPTILE_COMPACT_INTERVAL_S": "0.3", "PRIORMAP_MAPTILE_COMPACT_MIN_NEW_LAYERS": "1"}
    with (
        maptile_process(root / "map.zarr", root, zenoh=False, env=env) as mp,
        MapTileClient(mp.grpc_target) as c,
    ):
        _ingest(c, 0, TRAVERSALS)
        _wait_until_merged(c, mp, TRAVERSALS)
        yield mp, c


def test_a_merged_cache_holds_voxels_and_answers_what_the_service_answers(compacting) -> None:
    _, client = compacting
    plain = TileCache(client, "PIT", descriptor_dim=D)
    merged = TileCache(client, "PIT", descriptor_dim=D, merged=True)
    plain_bytes = plain.update(POSE, 60.0).received_bytes
    merged_bytes = merged.update(POSE, 60.0).received_bytes
    assert merged_bytes < 0.5 * plain_bytes  # 5 traversals of one scene: one set of voxels
    for range_m in (15.0, 40.0):
        query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=range_m, columns=COLUMNS)
        served, local = client.get_patch(query), merged.patch(query)
        assert [p.layer.layer_id for p in local.layers] == [p.layer.layer_id for p in served.layers]
        assert all(p.layer.is_merged for p in local.layers)
        for name in COLUMNS:
            np.testing.assert_array_equal(local.columns[name], served.columns[name], err_msg=name)
    assert merged.update(POSE, 60.0).unchanged_tiles == len(TILES)  # current: nothing sent again


@pytest.mark.parametrize("merged", [True, False])
def test_a_cache_serves_the_traversal_count_of_each_point(compacting, merged) -> None:
    _, client = compacting
    cache = TileCache(client, "PIT", D, ("xyz_city", "confidence", "rgb", "traversal_count"), merged=merged)
    cache.update(POSE, 60.0)
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=40.0, columns=("xyz_ego", "traversal_count"))
    local = cache.patch(query).columns["traversal_count"]
    if merged:  # the voxels, as the service serves them; most seen by several of the 5 traversals
        np.testing.assert_array_equal(local, client.get_patch(query).columns["traversal_count"])
        assert local.max() == TRAVERSALS and np.median(local) > 1
    else:  # every traversal's own points: one each
        assert local.dtype == np.uint32 and (local == 1).all() and len(local) > 5000


def test_a_query_that_excludes_a_merged_traversal_is_refused_by_the_cache_not_the_service(compacting) -> None:
    _, client = compacting
    merged = TileCache(client, "PIT", descriptor_dim=D, merged=True)
    merged.update(POSE, 60.0)
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=30.0, exclude_traversal_ids=("trav-0001",))
    with pytest.raises(FailedPrecondition, match="only merged"):
        merged.patch(query)
    served = client.get_patch(query)
    assert served.excluded_traversal_ids == ("trav-0001",) and not any(
        p.layer.is_merged for p in served.layers
    )
    plain = TileCache(client, "PIT", descriptor_dim=D)
    plain.update(POSE, 60.0)
    np.testing.assert_array_equal(plain.patch(query).columns["xyz_ego"], served.columns["xyz_ego"])


def test_a_new_compaction_reaches_a_merged_cache_and_a_new_drive_every_cache(compacting) -> None:
    mp, client = compacting
    plain = TileCache(client, "PIT", descriptor_dim=D)
    merged = TileCache(client, "PIT", descriptor_dim=D, merged=True)
    plain.update(POSE, 60.0)
    merged.update(POSE, 60.0)
    _ingest(client, TRAVERSALS, 1)  # a new drive: every tile's version moves for both caches
    assert plain.update(POSE, 60.0).received_tiles == len(TILES)
    merged.update(POSE, 60.0)  # may hold the new drive's layers beside the old merged layer
    _wait_until_merged(client, mp, TRAVERSALS + 1)
    # The compaction changed no traversal layer: the plain cache is current, the merged one is not.
    assert plain.update(POSE, 60.0).unchanged_tiles == len(TILES)
    assert merged.update(POSE, 60.0).received_tiles == len(TILES)
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=40.0, columns=COLUMNS)
    local = merged.patch(query)
    assert all(len(p.layer.covers) == TRAVERSALS + 1 for p in local.layers)
    np.testing.assert_array_equal(local.columns["xyz_ego"], client.get_patch(query).columns["xyz_ego"])


def test_the_perception_prior_source_asks_the_service_when_its_merged_cache_cannot_answer(compacting) -> None:
    from priormap_perception.serving.priors import STATUS_OK, PriorSource

    mp, client = compacting
    source = PriorSource(mp.grpc_target, range_m=40.0, margin_m=10.0, merged_tiles=True)
    try:
        keeps = PatchQuery(city="PIT", city_T_ego=POSE, range_m=40.0, columns=COLUMNS)
        drops = PatchQuery(
            city="PIT", city_T_ego=POSE, range_m=40.0, columns=COLUMNS, current_log_id="log-0002"
        )
        for query in (keeps, drops):
            result = source.fetch("PIT", query, use_prior=True)
            assert result.status == STATUS_OK and result.patch is not None
            served = client.get_patch(query)
            np.testing.assert_array_equal(result.patch.columns["xyz_ego"], served.columns["xyz_ego"])
        assert result.patch.excluded_traversal_ids == ("trav-0002",)
    finally:
        source.close()


def test_the_perception_prior_source_merges_each_patch_at_the_voxel_it_is_given(compacting) -> None:
    from priormap_perception.serving.priors import STATUS_OK, PriorSource
    from priormap_perception.serving.settings import PerceptionSettings

    mp, client = compacting
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=40.0, columns=COLUMNS)
    source = PriorSource(mp.grpc_target, range_m=40.0, margin_m=10.0, merged_tiles=True, merge_voxel_m=0.4)
    try:
        result = source.fetch("PIT", query, use_prior=True)
    finally:
        source.close()
    assert result.status == STATUS_OK and result.patch is not None and result.patch.merged
    merged = client.get_patch(replace(query, merge_voxel_m=0.4))
    np.testing.assert_array_equal(result.patch.columns["xyz_ego"], merged.columns["xyz_ego"])
    assert 0 < result.patch.point_count < client.get_patch(query).point_count
    with pytest.raises(ValueError, match=r"(?s)prior_merge_voxel_m.*too small"):  # as the service refuses it
        PerceptionSettings(prior_merge_voxel_m=0.001)
