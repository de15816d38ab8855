"""Re-ingest while vehicles read, against a real service process on loopback with the cache off.

The layers a commit replaces stay readable until garbage collection, a grace period after they
were replaced, so a read that selected them just before the commit still finds their data.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap_client import MapTileClient
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_traversal
from tests.services.maptile.conftest import ingest
from tests.support.procs import maptile_process

QUERY = PatchQuery(city="PIT", city_T_ego=SE3.from_yaw(0.3, np.array([5.0, 5.0, 0.0])), range_m=60.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("reingest")
    env = {"PRIORMAP_MAPTILE_CACHE_BYTES": "0"}
    with maptile_process(root / "map.zarr", root, env=env, zenoh=False) as mp:
        yield mp


def _layer_ids(patch, traversal_id):
    return {pl.layer.layer_id for pl in patch.layers if pl.layer.traversal_id == traversal_id}


def test_replaced_layers_stay_readable_after_the_commit(server):
    store = server.log_path.parent / "map.zarr"
    meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=300)
    with MapTileClient(server.grpc_target) as client:
        client.ingest_traversal(meta, layers)
        first = _layer_ids(client.get_patch(QUERY), meta.traversal_id)
        client.ingest_traversal(meta, layers)
        second = _layer_ids(client.get_patch(QUERY), meta.traversal_id)
    assert first and second and first.isdisjoint(second)
    for layer_id in first:  # replaced, not yet collected: a read that chose them still finds them
        assert (store / "layers" / layer_id / "xyz_city" / "zarr.json").is_file(), layer_id


def test_reads_during_reingests_never_fail(server):
    meta, layers = synthetic_traversal(1, city="PIT", points_per_tile=300)
    errors: list[Exception] = []
    done = threading.Event()
    with MapTileClient(server.grpc_target, timeout_s=30) as client:
        client.ingest_traversal(meta, layers)

        def reingest():
            try:
                for _ in range(8):
                    client.ingest_traversal(meta, layers)
            finally:
                done.set()

        writer = threading.Thread(target=reingest)
        writer.start()
        calls = 0
        while not done.is_set() and calls < 400:
            calls += 1
            try:
                client.get_tiles("PIT", QUERY.city_T_ego, 60.0, {})
                client.get_patch(QUERY)
            except Exception as exc:
                errors.append(exc)
        writer.join(timeout=60)
    assert calls > 0 and not errors, errors[:3]


def test_garbage_collection_waits_a_grace_period_after_the_replacement(tmp_path):
    service = MapTileService(MapStore(str(tmp_path / "map.zarr"), descriptor_dim=8), cache_bytes=0)
    try:
        meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=50, descriptor_dim=8)
        old = {layer.layer_id for layer in ingest(service, meta, layers).layers}
        for layer_id in old:  # written long ago
            attrs = service.store.layer_attributes(layer_id)
            service.store._put_group(f"layers/{layer_id}", dict(attrs, created_time_ns=1))
        new = {layer.layer_id for layer in ingest(service, meta, layers).layers}
        assert service.garbage_collect(grace_s=600.0) == []  # replaced a moment ago: kept
        assert set(service.garbage_collect(grace_s=0.0)) == old
        assert set(service.store.list_layer_ids()) == new
    finally:
        service.close()
