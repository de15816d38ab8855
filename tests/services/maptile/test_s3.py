"""The map-tile service on S3-compatible object storage: a real SeaweedFS server on loopback."""

from __future__ import annotations

import numpy as np
import pytest

from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap_client import MapTileClient
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore, S3Options
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process
from tests.support.seaweed import seaweed_s3

QUERY = PatchQuery(city="PIT", city_T_ego=SE3.from_yaw(1.1, np.array([-7.0, 12.0, 0.0])), range_m=45.0)


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    with seaweed_s3(tmp_path_factory.mktemp("seaweed")) as info:
        yield info


def test_service_process_on_s3_commits_serves_deletes_and_restarts(s3, tmp_path):
    env = {
        "PRIORMAP_MAPTILE_S3_ENDPOINT_URL": s3.endpoint_url,
        "PRIORMAP_MAPTILE_S3_ACCESS_KEY": s3.access_key,
        "PRIORMAP_MAPTILE_S3_SECRET_KEY": s3.secret_key,
    }
    url = "s3://priormap/maps/service"
    with (
        maptile_process(url, tmp_path / "a", env=env, zenoh=False) as mp,
        MapTileClient(mp.grpc_target) as client,
    ):
        for i in range(3):
            meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=1500)
            client.ingest_traversal(meta, layers)
        client.delete_traversal("trav-0002")
        before = client.get_patch(QUERY)
        assert {pl.layer.traversal_id for pl in before.layers} == {"trav-0000", "trav-0001"}
    # A restarted service (a stateless replica) reads the same catalog and points back from S3.
    with (
        maptile_process(url, tmp_path / "b", env=env, zenoh=False) as mp,
        MapTileClient(mp.grpc_target) as client,
    ):
        assert sorted(t.meta.traversal_id for t in client.list_traversals()) == ["trav-0000", "trav-0001"]
        after = client.get_patch(QUERY)
    for name in before.columns:
        assert np.array_equal(before.columns[name], after.columns[name])


def test_in_process_store_on_s3_matches_a_local_store(s3, tmp_path):
    options = S3Options(endpoint_url=s3.endpoint_url, access_key=s3.access_key, secret_key=s3.secret_key)
    remote = MapTileService(MapStore("s3://priormap/maps/compare", s3=options))
    local = MapTileService(MapStore(str(tmp_path / "local.zarr")))
    try:
        for service in (remote, local):
            for i in range(2):
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=700, seed=5)
                session = service.begin_traversal(meta)
                ids = [service.put_layer(session, t, p).layer_id for t, p in layers.items()]
                service.commit_traversal(session, ids)
        remote.cache.clear()
        a = remote.get_patch(remote.make_query(city="PIT", city_T_ego=QUERY.city_T_ego, range_m=45.0))
        b = local.get_patch(local.make_query(city="PIT", city_T_ego=QUERY.city_T_ego, range_m=45.0))
        assert a.point_count == b.point_count > 0
        for name in a.columns:
            assert np.array_equal(a.columns[name], b.columns[name])
        # Re-ingest on S3 replaces layers; garbage collection removes the replaced ones from the bucket
        # (after a grace period that lets reads which chose them finish; none here).
        meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=100, seed=6)
        old = {layer.layer_id for layer in remote.get_traversal(meta.traversal_id).layers}
        session = remote.begin_traversal(meta)
        remote.commit_traversal(
            session, [remote.put_layer(session, t, p).layer_id for t, p in layers.items()]
        )
        assert old <= set(remote.store.list_layer_ids())
        assert set(remote.garbage_collect(grace_s=0)) == old
        assert old.isdisjoint(remote.store.list_layer_ids())
    finally:
        remote.close()
        local.close()
