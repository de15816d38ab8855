"""Tokens on every transport of a real map-tile service on loopback: the Zenoh patch queryable asks
for the read token as gRPC and REST do, tile events are signed and a flood of spoofed ones costs
nothing, and liveness tells nothing about the map without the read token."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from priormap import keys, wire
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap.tile_events import accept_tile_event, event_signature
from priormap.transport import zenoh_config, zenoh_token_attachment
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

WRITE, READ, EVENTS = "tok-write", "tok-read", "tok-events"
QUERY = PatchQuery(city="PIT", city_T_ego=SE3.from_yaw(0.2, np.array([3.0, 1.0, 0.0])), range_m=30.0)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("tokens")
    env = {
        "PRIORMAP_MAPTILE_WRITE_TOKEN": WRITE,
        "PRIORMAP_MAPTILE_READ_TOKEN": READ,
        "PRIORMAP_MAPTILE_EVENT_TOKEN": EVENTS,
        "PRIORMAP_MAPTILE_REFRESH_INTERVAL_S": "0",  # reloads come from events only
        "PRIORMAP_MAPTILE_EVENT_REFRESH_INTERVAL_S": "0.2",
    }
    with maptile_process(root / "map.zarr", root, env=env) as mp:
        with MapTileClient(mp.grpc_target, token=WRITE) as client:
            meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=300)
            client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture
def session(server):
    with zenoh.open(zenoh_config("peer", [server.zenoh_endpoint], [], False)) as s:
        time.sleep(0.3)  # let the declarations meet
        yield s


def _http(server, token=""):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=server.http_base, timeout=10, headers=headers)


def _metric(server, name):
    with _http(server) as http:
        for line in http.get("/metrics").text.splitlines():
            if line.startswith(name + " "):
                return float(line.split()[1])
    return 0.0


# ----------------------------------------------------------------------- Zenoh queryable


@pytest.mark.parametrize("token", ["", "wrong", WRITE])
def test_zenoh_patch_queries_need_the_read_token(session, token):
    payload = wire.query_to_proto(QUERY).SerializeToString()
    replies = list(
        session.get(
            keys.PATCH_QUERYABLE, payload=payload, attachment=zenoh_token_attachment(token), timeout=5.0
        )
    )
    assert len(replies) == 1 and replies[0].err is not None
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "PermissionDenied" and body["field"] == "authorization"


def test_zenoh_patch_queries_with_the_read_token_are_answered(server, session):
    payload = wire.query_to_proto(QUERY).SerializeToString()
    replies = list(
        session.get(
            keys.PATCH_QUERYABLE, payload=payload, attachment=zenoh_token_attachment(READ), timeout=5.0
        )
    )
    assert len(replies) == 1 and replies[0].ok is not None
    patch = wire.patch_from_blob(replies[0].ok.payload.to_bytes())
    with MapTileClient(server.grpc_target, token=READ) as client:
        expected = client.get_patch(QUERY)
    assert patch.point_count == expected.point_count > 0


# --------------------------------------------------------------------------- tile events


def test_published_events_are_signed(server, session):
    received = []
    session.declare_subscriber(
        keys.TILE_EVENTS_ALL,
        lambda s: received.append(
            (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else None)
        ),
    )
    time.sleep(0.3)
    meta, layers = synthetic_traversal(1, city="PIT", points_per_tile=50)
    with MapTileClient(server.grpc_target, token=WRITE) as client:
        client.ingest_traversal(meta, layers)
    deadline = time.monotonic() + 10
    while len(received) < len(layers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(received) == len(layers)
    assert {accept_tile_event(k, p, a, EVENTS) for k, p, a in received} == set(layers)
    assert all(accept_tile_event(k, p, a, "another key") is None for k, p, a in received)
    assert all(accept_tile_event(k, p, None, EVENTS) is None for k, p, _ in received)


def _flood(session, count, token=""):
    tile = TileKey("PIT", 0, 0)
    key = keys.tile_event_key(tile)
    for i in range(count):
        payload = json.dumps({"kind": "commit", "city": "PIT", "traversal_id": f"spoof-{i}"}).encode()
        attachment = event_signature(key, payload, token) if token else None
        session.put(key, payload, attachment=attachment)


def _threads(pid):
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    raise AssertionError("no Threads line")


def test_spoofed_events_are_dropped_and_cost_no_reload(server, session):
    reloads = _metric(server, "priormap_maptile_event_reloads_total")
    threads = _threads(server.proc.pid)
    _flood(session, 2000)  # unsigned: anyone on the Zenoh network
    deadline = time.monotonic() + 10
    while _metric(server, "priormap_maptile_events_rejected_total") < 2000 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _metric(server, "priormap_maptile_events_rejected_total") >= 2000
    assert _metric(server, "priormap_maptile_event_reloads_total") == reloads
    assert _threads(server.proc.pid) <= threads + 2


def test_a_flood_of_signed_events_costs_a_few_reloads(server, session):
    reloads = _metric(server, "priormap_maptile_event_reloads_total")
    threads = _threads(server.proc.pid)
    _flood(session, 2000, EVENTS)  # e.g. another replica gone wrong
    time.sleep(1.5)
    added = _metric(server, "priormap_maptile_event_reloads_total") - reloads
    assert 1 <= added <= 12, added  # at most one per 0.2 s while the flood lasts, not one per event
    assert _threads(server.proc.pid) <= threads + 2


# ------------------------------------------------------------------------ health, status


def test_liveness_tells_nothing_about_the_map(server):
    with _http(server) as http:
        response = http.get("/healthz")
        assert response.status_code == 200 and response.json() == {"status": "ok"}
        assert http.get("/v1/status").status_code == 401
        metrics = http.get("/metrics").text
        assert "priormap_maptile_traversals" not in metrics and "priormap_maptile_layers " not in metrics
    with _http(server, "wrong") as http:
        assert http.get("/v1/status").status_code == 401
    with _http(server, READ) as http:
        status = http.get("/v1/status").json()
    assert status["status"] == "ok" and status["traversals"] >= 1 and status["layers"] >= 9
    assert status["cities"] == ["PIT"]
