"""Differential tile fetch and the vehicle-side tile cache; the service's byte-bounded LRU."""

from __future__ import annotations

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap_client import MapTileClient, TileCache
from priormap_maptile.cache import ByteLRU
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiles")
    with maptile_process(root / "map.zarr", root, zenoh=False) as mp:
        tiles = [TileKey("PIT", tx, ty) for tx in range(-3, 4) for ty in range(-1, 2)]
        with MapTileClient(mp.grpc_target) as client:
            for i in range(3):
                meta, layers = synthetic_traversal(i, city="PIT", tiles=tiles, points_per_tile=400)
                client.ingest_traversal(meta, layers)
        yield mp


def test_differential_fetch_sends_only_new_or_changed_tiles(server):
    with MapTileClient(server.grpc_target) as client:
        cache = TileCache(client, "PIT", descriptor_dim=64)
        at_origin = SE3.from_yaw(0.0, np.array([0.0, 0.0, 0.0]))
        first = cache.update(at_origin, 60.0)
        # x in [-60, 60] touches tiles tx = -2..1; the map has ty = -1..1: 12 tiles.
        assert (first.received_tiles, first.removed_tiles, first.unchanged_tiles) == (12, 0, 0)
        # received rows keep the service's banded order, so the cache crops by band as the service does
        records = [record for _, entries in cache._tiles.values() for record, _ in entries]
        assert records and all(len(r.bands) == 11 for r in records)
        again = cache.update(at_origin, 60.0)
        assert (again.received_tiles, again.removed_tiles, again.unchanged_tiles) == (0, 0, 12)
        # Drive 100 m east (x in [40, 160]): tx = -2, -1 leave, tx = 2, 3 come in, tx = 0, 1 stay.
        moved = cache.update(SE3.from_yaw(0.0, np.array([100.0, 0.0, 0.0])), 60.0)
        assert (moved.received_tiles, moved.removed_tiles, moved.unchanged_tiles) == (6, 6, 6)
        assert {k.tx for k in cache.versions} == {0, 1, 2, 3}
        # A new traversal over tile (2, 0) changes only that tile's version.
        meta, layers = synthetic_traversal(7, city="PIT", tiles=[TileKey("PIT", 2, 0)], points_per_tile=100)
        client.ingest_traversal(meta, layers)
        changed = cache.update(SE3.from_yaw(0.0, np.array([100.0, 0.0, 0.0])), 60.0)
        assert (changed.received_tiles, changed.unchanged_tiles) == (1, 11)


def test_local_crop_equals_the_service_patch(server):
    with MapTileClient(server.grpc_target) as client:
        cache = TileCache(client, "PIT", descriptor_dim=64)
        rng = np.random.default_rng(3)
        for _ in range(8):
            pose = SE3.from_yaw(
                rng.uniform(-3, 3), np.array([rng.uniform(-80, 80), rng.uniform(-30, 30), 0.0])
            )
            cache.update(pose, 70.0)
            query = PatchQuery(
                city="PIT", city_T_ego=pose, range_m=float(rng.uniform(10, 70)), current_log_id="log-0001"
            )
            local = cache.patch(query)
            remote = client.get_patch(query)
            assert local.point_count == remote.point_count > 0
            for name in remote.columns:
                assert np.array_equal(local.columns[name], remote.columns[name])
            assert local.excluded_traversal_ids == remote.excluded_traversal_ids == ("trav-0001",)
        with pytest.raises(InvalidArgument):
            cache.patch(PatchQuery(city="MIA", city_T_ego=SE3.identity(), range_m=5.0))


def test_lru_keeps_within_its_byte_budget():
    lru = ByteLRU(budget_bytes=10_000)
    arrays = {i: np.zeros(3000, np.uint8) for i in range(5)}
    for i, a in arrays.items():
        lru.put(("layer", i), a)
    assert lru.nbytes <= 10_000 and len(lru) == 3
    assert lru.get(("layer", 0)) is None and lru.get(("layer", 4)) is not None
    lru.get(("layer", 2))  # refresh 2, then insert: 3 is the least recently used and goes
    lru.put(("layer", 9), np.zeros(3000, np.uint8))
    assert lru.get(("layer", 3)) is None and lru.get(("layer", 2)) is not None
    lru.put(("huge", 0), np.zeros(20_000, np.uint8))  # larger than the budget: not cached
    assert lru.get(("huge", 0)) is None and lru.nbytes <= 10_000
    lru.discard_prefix("layer")
    assert len(lru) == 0 and lru.nbytes == 0


def test_service_never_holds_more_than_its_budget(tmp_path):
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(tmp_path / "m.zarr")), cache_bytes=2 << 20)
    try:
        for i in range(3):
            meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=2000)
            session = service.begin_traversal(meta)
            service.commit_traversal(
                session, [service.put_layer(session, t, p).layer_id for t, p in layers.items()]
            )
        patch = service.get_patch(service.make_query(city="PIT", city_T_ego=SE3.identity(), range_m=75.0))
        assert patch.nbytes > 5 << 20  # far more than the cache may hold
        assert service.cache.nbytes <= 2 << 20
        again = service.get_patch(service.make_query(city="PIT", city_T_ego=SE3.identity(), range_m=75.0))
        assert np.array_equal(again.columns["descriptor"], patch.columns["descriptor"])
    finally:
        service.close()
