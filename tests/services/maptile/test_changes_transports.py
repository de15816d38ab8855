"""Map changes over every transport of a real map-tile process on loopback: a commit through the client SDK
carries them, REST lists them and the coverage, gRPC, REST and Zenoh patches leave out what a later drive
contradicted, a caching vehicle never receives it, Zenoh announces each changed tile, and the service
refuses malformed or foreign changes without committing anything."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
import zenoh

from priormap import keys, wire, wire_changes
from priormap.changes import KIND_REMOVED, ChangeVerdict, TileChange, TraversalChanges, cells_of
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, PermissionDenied
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap.transport import zenoh_config, zenoh_token_attachment
from priormap.v1 import maptile_pb2, maptile_pb2_grpc
from priormap_client import MapTileClient, TileCache
from priormap_maptile.store import MapStore
from tests.services.maptile.change_scene import (
    CITY,
    T0_POINTS,
    T1_POINTS,
    D,
    P,
    Q,
    R,
    T,
    U,
    has_point,
    layers,
    meta,
    trav1_changes,
)
from tests.support.procs import MapTileProcess, maptile_process

READ, WRITE = "changes-read", "changes-write"
AUTH = {"Authorization": f"Bearer {READ}"}
CENTRE = SE3.from_yaw(0.0, np.array([50.0, 25.0, 0.0]))
QUERY = PatchQuery(city=CITY, city_T_ego=CENTRE, range_m=50.0)


@dataclass
class Scene:
    mp: MapTileProcess
    events: list[dict[str, Any]] = field(default_factory=list)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Scene]:
    """trav-0, then trav-1 with its changes committed through the SDK while a subscriber listens."""
    root = tmp_path_factory.mktemp("changes")
    env = {"PRIORMAP_MAPTILE_READ_TOKEN": READ, "PRIORMAP_MAPTILE_WRITE_TOKEN": WRITE}
    MapStore(str(root / "map.zarr"), descriptor_dim=D).close()
    with maptile_process(root / "map.zarr", root, env=env) as mp:
        found = Scene(mp)
        arrived = threading.Event()

        def on_sample(sample: Any) -> None:
            found.events.append(dict(json.loads(sample.payload.to_bytes()), key=str(sample.key_expr)))
            if len(found.events) >= 3:
                arrived.set()

        with zenoh.open(zenoh_config("peer", [mp.zenoh_endpoint], [], False)) as session:
            session.declare_subscriber(keys.CHANGE_EVENTS_ALL, on_sample)
            time.sleep(0.5)  # let the subscription reach the service
            with MapTileClient(mp.grpc_target, token=WRITE) as client:
                client.ingest_traversal(meta(0), layers(T0_POINTS))
                client.ingest_traversal(meta(1), layers(T1_POINTS), changes=trav1_changes())
                # trav-2 drives elsewhere in the city and judges trav-1's change of U
                client.ingest_traversal(
                    meta(2), layers({FAR: [(260.0, 10.0, 0.1)]}), changes=trav2_verdicts()
                )
            assert arrived.wait(10), found.events
            yield found


@pytest.fixture
def http(scene: Scene) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=scene.mp.http_base, timeout=10, headers=AUTH) as c:
        yield c


@pytest.fixture
def reader(scene: Scene) -> Iterator[MapTileClient]:
    with MapTileClient(scene.mp.grpc_target, token=READ) as c:
        yield c


FAR = TileKey(CITY, 5, 0)  # away from every query of this module


def trav2_verdicts() -> TraversalChanges:
    """trav-2 confirms trav-1's removal of R and refutes one of its repainted cells."""
    r_cell, paint = cells_of(np.array([R])), np.array([[140, 60]])
    return TraversalChanges(
        "trav-2", CITY, meta(2).start_time_ns, (), (ChangeVerdict("trav-1", U, r_cell, paint),)
    )


def test_zenoh_announces_each_changed_tile_and_each_verdict(scene: Scene) -> None:
    changed = [e for e in scene.events if e["kind"] == "changed"]
    by_tile = {keys.parse_tile_event_key(e["key"], keys.CHANGE_EVENTS): e for e in changed}
    (verdict,) = [e for e in scene.events if e["kind"] != "changed"]
    assert keys.parse_tile_event_key(verdict["key"], keys.CHANGE_EVENTS) == U
    assert verdict["kind"] == "confirmed" and verdict["traversal_id"] == "trav-1"
    assert verdict["judged_by"] == "trav-2" and (verdict["confirmed_cells"], verdict["refuted_cells"]) == (
        1,
        1,
    )
    assert set(by_tile) == {T, U}
    assert by_tile[U]["kind"] == "changed" and by_tile[U]["traversal_id"] == "trav-1"
    assert by_tile[U]["score"] == pytest.approx(0.04) and by_tile[U]["kinds"] == ["removed", "appearance"]
    assert by_tile[T]["observed_time_ns"] == meta(1).start_time_ns and by_tile[T]["version"]


def test_rest_lists_the_changes_since_a_time(http: httpx.Client) -> None:
    items = http.get("/v1/changes", params={"city": CITY}).json()
    assert [(i["tx"], i["ty"], i["traversal_id"]) for i in items] == [(0, 0, "trav-1"), (1, 0, "trav-1")]
    u = items[1]
    assert u["kinds"] == ["removed", "appearance"] and u["area_m2"]["appearance"] == pytest.approx(0.75)
    assert u["changed_area_m2"] == pytest.approx(1.0) and u["contradicted_voxels"] == 1
    assert u["cells_m"][0] == [60.0, 20.0] and u["bbox_m"] == [60.0, 20.0, 71.5, 31.0]
    assert not u["truncated"] and u["cell_count"] == 4
    capped = http.get("/v1/changes", params={"city": CITY, "max_cells": 2}).json()[1]
    assert len(capped["cells_m"]) == 2 and capped["truncated"] and capped["cell_count"] == 4
    start = meta(1).start_time_ns
    assert len(http.get("/v1/changes", params={"city": CITY, "since": start}).json()) == 2
    assert http.get("/v1/changes", params={"city": CITY, "since": start + 1}).json() == []
    scored = http.get("/v1/changes", params={"city": CITY, "min_score": 0.01}).json()
    assert [(i["tx"], i["ty"]) for i in scored] == [(1, 0)]


@pytest.mark.parametrize(
    ("params", "status"),
    [
        ({"city": CITY, "since": -1}, 422),
        ({"city": CITY, "min_score": 2}, 422),
        ({"city": CITY, "min_score": "x"}, 422),
        ({}, 422),
        ({"city": "syn"}, 400),
        ({"city": "XYZ"}, 404),
    ],
)
def test_rest_refuses_bad_change_queries(http: httpx.Client, params: dict[str, Any], status: int) -> None:
    answer = http.get("/v1/changes", params=params)
    assert answer.status_code == status and answer.json()["message"]


def test_rest_changes_need_the_read_token(scene: Scene) -> None:
    assert httpx.get(f"{scene.mp.http_base}/v1/changes", params={"city": CITY}).status_code == 401


def test_coverage_carries_the_change_score(http: httpx.Client, reader: MapTileClient) -> None:
    rest = {(r["tx"], r["ty"]): r for r in http.get("/v1/coverage", params={"city": CITY}).json()}
    assert rest[(1, 0)]["change_score"] == pytest.approx(0.04)
    assert rest[(0, 0)]["last_changed_ns"] == meta(1).start_time_ns
    grpc_rows = {(r.key.tx, r.key.ty): r for r in reader.coverage(CITY)}
    assert grpc_rows[(0, 0)].change_score == pytest.approx(1 / 400)
    assert grpc_rows[(1, 0)].last_changed_ns == meta(1).start_time_ns


def _city_xyz(xyz_ego: np.ndarray) -> np.ndarray:
    return xyz_ego + CENTRE.translation.astype(np.float32)  # the query pose has no rotation


def test_grpc_patches_leave_out_contradicted_points_unless_kept(reader: MapTileClient) -> None:
    default = _city_xyz(reader.get_patch(QUERY).columns["xyz_ego"])
    assert not has_point(default, P) and not has_point(default, R) and has_point(default, Q)
    kept = PatchQuery(city=CITY, city_T_ego=CENTRE, range_m=50.0, keep_contradicted=True)
    xyz = _city_xyz(reader.get_patch(kept).columns["xyz_ego"])
    assert has_point(xyz, P) and has_point(xyz, R) and len(xyz) == len(default) + 2


def test_rest_patches_leave_out_contradicted_points_unless_kept(http: httpx.Client) -> None:
    params = {"city": CITY, "tx_m": 50.0, "ty_m": 25.0, "range_m": 50.0}
    default = np.load(io.BytesIO(http.get("/v1/patch", params=params).content))
    assert not has_point(_city_xyz(default["xyz_ego"]), P)
    assert has_point(_city_xyz(default["xyz_ego"]), Q)
    kept = http.get("/v1/patch", params={**params, "keep_contradicted": "true"})
    assert has_point(_city_xyz(np.load(io.BytesIO(kept.content))["xyz_ego"]), P)


def test_zenoh_patches_leave_out_contradicted_points(scene: Scene) -> None:
    with zenoh.open(zenoh_config("peer", [scene.mp.zenoh_endpoint], [], False)) as session:
        time.sleep(0.3)
        replies = list(
            session.get(
                keys.PATCH_QUERYABLE,
                payload=wire.query_to_proto(QUERY).SerializeToString(),
                attachment=zenoh_token_attachment(READ),
                timeout=10.0,
            )
        )
    assert len(replies) == 1 and replies[0].ok is not None
    xyz = _city_xyz(wire.patch_from_blob(replies[0].ok.payload.to_bytes()).columns["xyz_ego"])
    assert not has_point(xyz, P) and has_point(xyz, Q)


def test_a_caching_vehicle_never_receives_a_contradicted_point(reader: MapTileClient) -> None:
    cache = TileCache(reader, CITY, D)
    cache.update(CENTRE, 50.0)
    patch = cache.patch(QUERY)
    assert np.array_equal(patch.columns["xyz_ego"], reader.get_patch(QUERY).columns["xyz_ego"])
    with pytest.raises(FailedPrecondition, match="keep_contradicted"):
        cache.patch(PatchQuery(city=CITY, city_T_ego=CENTRE, range_m=50.0, keep_contradicted=True))
    replay = PatchQuery(city=CITY, city_T_ego=CENTRE, range_m=50.0, current_log_id="log-1")
    with pytest.raises(FailedPrecondition, match="trav-1"):  # its evidence shaped the cached tiles
        cache.patch(replay)
    assert has_point(_city_xyz(reader.get_patch(replay).columns["xyz_ego"]), P)  # the service answers


def _bad_cells_request(session_id: str, layer_ids: list[str]) -> maptile_pb2.CommitTraversalRequest:
    request = maptile_pb2.CommitTraversalRequest(session_id=session_id, layer_ids=layer_ids)
    request.tile_changes.extend(wire_changes.tile_changes_to_proto(trav1_changes(meta(5))))
    request.tile_changes[1].cells = request.tile_changes[1].cells[:-3]  # not whole int32 pairs
    return request


def test_malformed_or_foreign_changes_are_refused_and_commit_nothing(
    scene: Scene, reader: MapTileClient
) -> None:
    with MapTileClient(scene.mp.grpc_target, token=WRITE) as client:
        session = client.begin_traversal(meta(5))
        ids = [client.put_layer(session, t, lp) for t, lp in layers({T: [(5.0, 5.0, 0.1)]}).items()]
        with grpc.insecure_channel(scene.mp.grpc_target) as channel:
            stub = maptile_pb2_grpc.MapTileServiceStub(channel)
            with pytest.raises(grpc.RpcError) as refused:
                stub.CommitTraversal(
                    _bad_cells_request(session, ids), metadata=(("authorization", f"Bearer {WRITE}"),)
                )
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert refused.value.details().startswith("tile_changes[1].cells:")
        with pytest.raises(InvalidArgument, match=r"changes\.traversal_id"):
            client.commit_traversal(session, ids, changes=trav1_changes(meta(6)))
        assert "trav-5" not in {t.meta.traversal_id for t in reader.list_traversals()}
        client.commit_traversal(session, ids, changes=trav1_changes(meta(5)))  # still open: a fixed retry
        client.delete_traversal("trav-5")


def test_delete_removes_a_traversals_changes(scene: Scene, http: httpx.Client) -> None:
    with MapTileClient(scene.mp.grpc_target, token=WRITE) as client:
        client.ingest_traversal(meta(7), layers({T: [(6.0, 6.0, 0.1)]}), changes=trav1_changes(meta(7)))
        listed = http.get("/v1/changes", params={"city": CITY}).json()
        assert {i["traversal_id"] for i in listed} == {"trav-1", "trav-7"}
        client.delete_traversal("trav-7")
    assert {i["traversal_id"] for i in http.get("/v1/changes", params={"city": CITY}).json()} == {"trav-1"}


def test_grpc_lists_the_change_records_of_some_tiles(reader: MapTileClient, http: httpx.Client) -> None:
    (record,) = reader.list_changes(CITY, [U])
    assert record.traversal_id == "trav-1" and record.observed_time_ns == meta(1).start_time_ns
    assert [c.tile for c in record.tiles] == [U]  # cut to the asked tiles
    assert record.tiles[0].to_json() == trav1_changes().tiles[1].to_json()
    assert [c.tile for c in reader.list_changes(CITY, [T, U])[0].tiles] == [T, U]
    assert reader.list_changes(CITY, [U], before_ns=meta(1).start_time_ns) == []
    with pytest.raises(InvalidArgument, match="tiles"):
        reader.list_changes(CITY, [TileKey("OTH", 0, 0)])
    with pytest.raises(NotFound):
        reader.list_changes("XYZ", [])
    # trav-2's verdict went over the SDK's commit: R's removal is confirmed, by trav-2
    (item,) = http.get("/v1/changes", params={"city": CITY, "confirmed": "true"}).json()
    assert (item["tx"], item["ty"], item["traversal_id"]) == (1, 0, "trav-1")
    assert item["kinds"] == ["removed"] and item["cell_count"] == 1 and item["contradicted_voxels"] == 1
    assert (item["confirmed_by"], item["confirmed_time_ns"]) == ("trav-2", meta(2).start_time_ns)
    after = {"city": CITY, "confirmed": "true", "since": meta(2).start_time_ns + 1}
    assert http.get("/v1/changes", params=after).json() == []


def test_change_records_need_the_read_token(scene: Scene) -> None:
    with MapTileClient(scene.mp.grpc_target) as anonymous, pytest.raises(PermissionDenied):
        anonymous.list_changes(CITY, [U])


def test_change_records_that_outgrow_a_message_are_refused_naming_the_tiles(tmp_path: Path) -> None:
    """Two records of 50,000 contradicted voxels each in U: 1.2 MB, above a 1 MiB message limit."""
    MapStore(str(tmp_path / "map.zarr"), descriptor_dim=D).close()
    env = {"PRIORMAP_MAPTILE_MAX_MESSAGE_BYTES": str(1 << 20)}
    vx, vy = np.meshgrid(np.arange(250, 500), np.arange(0, 200), indexing="ij")
    voxels = np.stack([vx.ravel(), vy.ravel(), np.zeros(vx.size, int)], axis=1)
    cell = cells_of(np.array([R]))
    with (
        maptile_process(tmp_path / "map.zarr", tmp_path, env=env, zenoh=False) as mp,
        MapTileClient(mp.grpc_target) as client,
    ):
        client.ingest_traversal(meta(0), layers(T0_POINTS))
        for i in (1, 2):
            big = TileChange(U, cell, [KIND_REMOVED], voxels, observed_cells=100)
            doc = TraversalChanges(f"trav-{i}", CITY, meta(i).start_time_ns, (big,))
            client.ingest_traversal(meta(i), layers(T1_POINTS), changes=doc)
        with pytest.raises(FailedPrecondition, match="ask for fewer") as refused:
            client.list_changes(CITY, [U])
        assert refused.value.field == "tiles"
        assert client.list_changes(CITY, [T]) == []  # the other tile answers
        assert len(client.list_changes(CITY, [U], before_ns=meta(2).start_time_ns)) == 1


@pytest.mark.parametrize(
    ("request_", "detail"),
    [
        (maptile_pb2.ListChangesRequest(city=CITY, tiles=[wire.tile_to_proto(U)] * 4097), "tiles:"),
        (maptile_pb2.ListChangesRequest(city="not a city!", tiles=[wire.tile_to_proto(U)]), "city:"),
        (maptile_pb2.ListChangesRequest(city=CITY, before_ns=-1), "before_ns:"),
    ],
)
def test_hostile_change_record_requests_are_refused_by_name(
    scene: Scene, request_: maptile_pb2.ListChangesRequest, detail: str
) -> None:
    with grpc.insecure_channel(scene.mp.grpc_target) as channel:
        stub = maptile_pb2_grpc.MapTileServiceStub(channel)
        with pytest.raises(grpc.RpcError) as refused:
            stub.ListChanges(request_, metadata=(("authorization", f"Bearer {READ}"),), timeout=10)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert refused.value.details().startswith(detail)
