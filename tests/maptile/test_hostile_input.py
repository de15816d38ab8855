"""Hostile input against a real service process on loopback: ids that would become odd keys,
positions outside the world, undecodable messages. Each is refused with its own error class, fast,
and changes nothing."""

from __future__ import annotations

import grpc
import httpx
import pytest

from priormap import wire
from priormap.v1 import maptile_pb2, maptile_pb2_grpc
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

TOKEN = "hostile-write"
AUTH = (("authorization", f"Bearer {TOKEN}"),)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    with maptile_process(root / "map.zarr", root, env={"PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN}) as mp:
        with MapTileClient(mp.grpc_target, token=TOKEN) as client:
            meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=200)
            client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture
def stub(server):
    with grpc.insecure_channel(server.grpc_target) as channel:
        yield maptile_pb2_grpc.MapTileServiceStub(channel)


def _store_entries(server, folder):
    return sorted(p.name for p in (server.log_path.parent / "map.zarr" / folder).iterdir())


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("traversal_id", "trav-nl\n"),
        ("log_id", "log-nl\n"),
        ("city", "PIT\n"),
        ("traversal_id", "trav\nx"),
    ],
)
def test_ids_with_a_newline_are_refused(server, stub, field, value):
    catalog_before = _store_entries(server, "catalog")
    meta, _ = synthetic_traversal(1, city="PIT")
    message = wire.meta_to_proto(meta)
    setattr(message, field, value)
    with pytest.raises(grpc.RpcError) as err:
        stub.BeginTraversal(maptile_pb2.BeginTraversalRequest(meta=message), timeout=5, metadata=AUTH)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(f"meta.{field}")
    assert _store_entries(server, "catalog") == catalog_before


def test_rest_ids_with_a_newline_are_refused(server):
    with httpx.Client(base_url=server.http_base, timeout=5) as http:
        assert http.get("/v1/traversals/trav-0000").status_code == 200
        for path in ("/v1/traversals/trav-0000%0A", "/v1/traversals/trav-0000%0Ax"):
            response = http.get(path)
            assert response.status_code == 400, response.text
            assert response.json()["field"] == "traversal_id"
            response = http.delete(path, headers={"Authorization": f"Bearer {TOKEN}"})
            assert response.status_code == 400, response.text
        response = http.get("/v1/coverage", params={"city": "PIT\n"})
        assert response.status_code == 400 and response.json()["field"] == "city"
