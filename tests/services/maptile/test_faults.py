"""Faults: SIGKILL in the middle of layer writes, then restart; concurrent writers over the same tiles."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np

from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap_client import MapTileClient
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process, start_maptile, stop_process

QUERY = PatchQuery(city="PIT", city_T_ego=SE3.from_yaw(0.2, np.array([1.0, 2.0, 0.0])), range_m=80.0)


def _store_layer_ids(store_path):
    return set(MapStore(str(store_path), create=False).list_layer_ids())


def test_sigkill_mid_write_keeps_commits_and_hides_the_partial_traversal(tmp_path):
    store = tmp_path / "map.zarr"
    mp = start_maptile(store, tmp_path, zenoh=False)
    try:
        with MapTileClient(mp.grpc_target) as client:
            meta_a, layers_a = synthetic_traversal(0, city="PIT", points_per_tile=4000)
            info_a = client.ingest_traversal(meta_a, layers_a)
            before = client.get_patch(QUERY)
            # Traversal B: many tiles, streamed until the process is killed under it.
            tiles = [t for t in layers_a] + [type(t)("PIT", t.tx + 3, t.ty) for t in layers_a]
            meta_b, layers_b = synthetic_traversal(1, city="PIT", tiles=tiles, points_per_tile=20000)
            session = client.begin_traversal(meta_b)
            written = []
            errors = []

            def writer():
                try:
                    for tile, points in layers_b.items():
                        written.append(client.put_layer(session, tile, points))
                except Exception as exc:  # the kill ends the stream
                    errors.append(exc)

            thread = threading.Thread(target=writer)
            thread.start()
            deadline = time.monotonic() + 30
            while len(written) < 3 and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(0.05)  # inside the next layer's stream or store write
            mp.proc.send_signal(signal.SIGKILL)
            mp.proc.wait(timeout=10)
            thread.join(timeout=30)
        assert written and errors, "the kill must interrupt the traversal write"
        assert len(written) < len(layers_b)
        # Uncommitted layers are in the store, but nothing names them.
        orphans = _store_layer_ids(store) - info_a_layer_ids(store)
        assert set(written) <= orphans
    finally:
        stop_process(mp.proc)

    with (
        maptile_process(store, tmp_path / "restart", zenoh=False) as mp2,
        MapTileClient(mp2.grpc_target) as client,
    ):
        catalog = client.list_traversals()
        assert [(t.meta.traversal_id, t.version) for t in catalog] == [(meta_a.traversal_id, info_a.version)]
        after = client.get_patch(QUERY)
        for name in before.columns:
            assert np.array_equal(before.columns[name], after.columns[name])
        # The retry succeeds and both are visible.
        client.ingest_traversal(meta_b, layers_b)
        assert {t.meta.traversal_id for t in client.list_traversals()} == {"trav-0000", "trav-0001"}
        both = client.get_patch(QUERY)
        assert {pl.layer.traversal_id for pl in both.layers} == {"trav-0000", "trav-0001"}
    # Garbage collection removes the killed writer's layers and nothing else.
    service = MapTileService(MapStore(str(store), create=False))
    try:
        removed = service.garbage_collect(grace_s=0)
        assert set(written) <= set(removed)
        committed = {layer.layer_id for m in service.list_traversals() for layer in m.layers}
        assert set(service.store.list_layer_ids()) == committed
    finally:
        service.close()


def info_a_layer_ids(store_path):
    store = MapStore(str(store_path), create=False)
    return {layer.layer_id for m in store.list_manifests() for layer in m.layers}


def test_two_writer_processes_over_the_same_tiles(tmp_path):
    store = tmp_path / "map.zarr"
    MapStore(str(store))  # create it once, so both processes open the same root
    with (
        maptile_process(store, tmp_path / "w1", zenoh=False) as w1,
        maptile_process(store, tmp_path / "w2", zenoh=False) as w2,
    ):
        results: dict[str, object] = {}

        def ingest(target, first):
            try:
                with MapTileClient(target) as client:
                    for i in range(first, first + 3):
                        meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=3000)
                        client.ingest_traversal(meta, layers)
                results[target] = "ok"
            except Exception as exc:
                results[target] = exc

        threads = [
            threading.Thread(target=ingest, args=(w1.grpc_target, 0)),
            threading.Thread(target=ingest, args=(w2.grpc_target, 10)),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert results == {w1.grpc_target: "ok", w2.grpc_target: "ok"}
        expected = {f"trav-{i:04d}" for i in (0, 1, 2, 10, 11, 12)}
        # Each replica sees the other's commits after its periodic catalog refresh (0.5 s here).
        for target in (w1.grpc_target, w2.grpc_target):
            with MapTileClient(target) as client:
                deadline = time.monotonic() + 10
                while {t.meta.traversal_id for t in client.list_traversals()} != expected:
                    assert time.monotonic() < deadline, "replica never saw the other writer's commits"
                    time.sleep(0.2)
                patch = client.get_patch(QUERY)
                assert {pl.layer.traversal_id for pl in patch.layers} == expected
                assert all(c.traversal_count == 6 for c in client.coverage("PIT"))
    # A fresh reader of the store sees the same: nothing lost.
    assert {m.meta.traversal_id for m in MapStore(str(store), create=False).list_manifests()} == expected


def test_concurrent_writers_in_one_process(tmp_path):
    service = MapTileService(MapStore(str(tmp_path / "m.zarr")))
    try:
        errors = []

        def ingest(i):
            try:
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=500)
                session = service.begin_traversal(meta)
                ids = [service.put_layer(session, t, p).layer_id for t, p in layers.items()]
                service.commit_traversal(session, ids)
            except Exception as exc:
                errors.append(exc)

        threads = [threading.Thread(target=ingest, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert len(service.list_traversals()) == 6
        assert all(c.traversal_count == 6 for c in service.coverage("PIT"))
    finally:
        service.close()


def test_refresh_never_applies_a_listing_older_than_a_local_commit(tmp_path):
    service = MapTileService(MapStore(str(tmp_path / "m.zarr")))
    try:
        meta_a, layers_a = synthetic_traversal(0, city="PIT", points_per_tile=50)
        session = service.begin_traversal(meta_a)
        service.commit_traversal(
            session, [service.put_layer(session, t, p).layer_id for t, p in layers_a.items()]
        )
        meta_b, layers_b = synthetic_traversal(1, city="PIT", points_per_tile=50)
        session_b = service.begin_traversal(meta_b)
        ids_b = [service.put_layer(session_b, t, p).layer_id for t, p in layers_b.items()]
        real_list = service.store.manifest_stamps  # the listing a refresh starts from
        calls = []

        def listing_then_commit():
            snapshot = real_list()  # taken before B's commit ...
            if not calls:
                service.commit_traversal(session_b, ids_b)  # ... which lands while the listing is in flight
            calls.append(len(snapshot))
            return snapshot

        service.store.manifest_stamps = listing_then_commit  # type: ignore[method-assign]
        service.refresh()
        assert calls[0] == 1 and len(calls) >= 2  # the stale listing was discarded and taken again
        assert {m.meta.traversal_id for m in service.list_traversals()} == {"trav-0000", "trav-0001"}
    finally:
        service.close()
