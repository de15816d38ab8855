"""REST and Zenoh transports of a real service process on loopback."""

from __future__ import annotations

import io
import json
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh

from priormap import keys, wire
from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap.transport import zenoh_config
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

TOKEN = "rest-token"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("rest")
    with maptile_process(root / "map.zarr", root, env={"PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN}) as mp:
        with MapTileClient(mp.grpc_target, token=TOKEN) as client:
            for i in range(2):
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=800, descriptor_dim=64)
                client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture
def http(server):
    with httpx.Client(base_url=server.http_base, timeout=10) as c:
        yield c


def test_health_metrics_catalog_coverage(http):
    assert http.get("/v1/status").json()["traversals"] == 2
    catalog = http.get("/v1/catalog").json()
    assert sorted(t["traversal_id"] for t in catalog) == ["trav-0000", "trav-0001"]
    assert all(t["status"] == "committed" and t["layer_count"] == 9 for t in catalog)
    coverage = http.get("/v1/coverage", params={"city": "PIT"}).json()
    assert len(coverage) == 9 and all(row["traversal_count"] == 2 for row in coverage)
    http.get("/v1/catalog")
    text = http.get("/metrics").text
    assert "priormap_maptile_traversals 2.0" in text
    assert 'priormap_maptile_requests_total{code="200",method="/v1/catalog",transport="http"} 2.0' in text
    assert 'priormap_maptile_requests_total{code="OK",method="CommitTraversal",transport="grpc"} 2.0' in text
    openapi = http.get("/openapi.json").json()
    assert "/v1/patch" in openapi["paths"] and http.get("/docs").status_code == 200


def test_patch_download_matches_grpc(server, http):
    yaw = 0.3
    qw, qz = np.cos(yaw / 2), np.sin(yaw / 2)
    response = http.get(
        "/v1/patch",
        params={
            "city": "PIT",
            "tx_m": 10.0,
            "ty_m": 5.0,
            "range_m": 40.0,
            "qw": qw,
            "qz": qz,
            "exclude": ["trav-0001"],
        },
    )
    assert response.status_code == 200
    assert response.headers["content-type"] == "application/x-npz"
    data = np.load(io.BytesIO(response.content))
    pose = SE3.from_quaternion(qw, 0, 0, qz, np.array([10.0, 5.0, 0.0]))
    with MapTileClient(server.grpc_target) as client:
        expected = client.get_patch(
            PatchQuery(
                city="PIT", city_T_ego=pose, range_m=40.0, exclude_traversal_ids=frozenset({"trav-0001"})
            )
        )
    assert int(response.headers["X-Priormap-Point-Count"]) == expected.point_count > 0
    for name in ("xyz_ego", "confidence", "rgb", "descriptor"):
        assert np.array_equal(data[name], expected.columns[name])
    assert set(data["layer_traversal_ids"]) == {"trav-0000"}


@pytest.mark.parametrize(
    ("params", "status", "field"),
    [
        ({"city": "PIT", "tx_m": 0, "ty_m": 0, "range_m": -3}, 400, "range_m"),
        ({"city": "PIT", "tx_m": 0, "ty_m": 0, "range_m": 10, "qw": 2.0}, 400, "city_T_ego.quaternion"),
        ({"city": "PIT", "tx_m": 0, "ty_m": 0, "range_m": 10, "columns": "xyz_ego,foo"}, 400, "columns"),
        ({"city": "XXX", "tx_m": 0, "ty_m": 0, "range_m": 10}, 404, "city"),
        ({"city": "pit", "tx_m": 0, "ty_m": 0, "range_m": 10}, 400, "city"),
    ],
)
def test_bad_patch_requests_get_json_errors(http, params, status, field):
    response = http.get("/v1/patch", params=params)
    assert response.status_code == status
    assert response.json()["field"] == field


def test_delete_needs_the_token(http):
    assert http.delete("/v1/traversals/trav-0000").status_code == 401
    assert (
        http.delete("/v1/traversals/trav-0000", headers={"Authorization": "Bearer nope"}).status_code == 401
    )
    assert http.get("/v1/status").json()["traversals"] == 2
    assert (
        http.delete("/v1/traversals/none-such", headers={"Authorization": f"Bearer {TOKEN}"}).status_code
        == 404
    )


def _session(server):
    config = zenoh_config("peer", [server.zenoh_endpoint], [], False)
    return zenoh.open(config)


def test_zenoh_tile_events_on_commit_and_delete(server):
    events: list[dict] = []
    got = threading.Event()

    def on_sample(sample):
        events.append(dict(json.loads(sample.payload.to_bytes()), key=str(sample.key_expr)))
        if sum(1 for e in events if e["kind"] == "delete") >= 9:
            got.set()

    with _session(server) as session:
        session.declare_subscriber(keys.TILE_EVENTS_ALL, on_sample)
        time.sleep(0.5)  # let the subscription reach the service
        meta, layers = synthetic_traversal(7, city="PIT", points_per_tile=50)
        with MapTileClient(server.grpc_target, token=TOKEN) as client:
            client.ingest_traversal(meta, layers)
            client.delete_traversal(meta.traversal_id)
        assert got.wait(10), events
    commits = [e for e in events if e["kind"] == "commit" and e["traversal_id"] == "trav-0007"]
    deletes = [e for e in events if e["kind"] == "delete" and e["traversal_id"] == "trav-0007"]
    assert len(commits) == len(deletes) == 9
    assert {keys.parse_tile_event_key(e["key"]) for e in commits} == set(layers)
    assert all(e["version"] for e in commits)


def test_zenoh_queryable_answers_patch_queries(server):
    pose = SE3.from_yaw(-0.4, np.array([0.0, 0.0, 0.0]))
    query = PatchQuery(city="PIT", city_T_ego=pose, range_m=30.0, current_log_id="log-0000")
    with _session(server) as session:
        time.sleep(0.3)
        replies = list(
            session.get(
                keys.PATCH_QUERYABLE, payload=wire.query_to_proto(query).SerializeToString(), timeout=10.0
            )
        )
        bad = wire.query_to_proto(PatchQuery(city="PIT", city_T_ego=pose, range_m=1.0))
        bad.range_m = -1
        errors = list(session.get(keys.PATCH_QUERYABLE, payload=bad.SerializeToString(), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    patch = wire.patch_from_blob(replies[0].ok.payload.to_bytes())
    with MapTileClient(server.grpc_target) as client:
        expected = client.get_patch(query)
    assert patch.excluded_traversal_ids == ("trav-0000",)
    assert np.array_equal(patch.columns["xyz_ego"], expected.columns["xyz_ego"])
    assert len(errors) == 1 and errors[0].err is not None
    assert json.loads(errors[0].err.payload.to_bytes())["field"] == "range_m"
