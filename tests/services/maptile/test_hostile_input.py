"""Hostile input against a real service process on loopback: ids that would become odd keys,
positions outside the world, undecodable messages. Each is refused with its own error class, fast,
and changes nothing."""

from __future__ import annotations

import json
import time

import grpc
import httpx
import pytest
import zenoh

from priormap import keys, wire
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap.transport import zenoh_config
from priormap.v1 import maptile_pb2, maptile_pb2_grpc
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.services.maptile.conftest import ingest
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


# ---------------------------------------------------------------- positions outside the world


def _patch_request(x_m, range_m=50.0):
    pose = wire.se3_to_proto(SE3.identity())
    pose.translation_m[0] = x_m
    return maptile_pb2.PatchRequest(city="PIT", city_T_ego=pose, range_m=range_m)


@pytest.mark.parametrize("x_m", [3e10, -3e10, 1e12, 1e300])
def test_grpc_positions_outside_the_world_are_refused_at_once(stub, x_m):
    request = _patch_request(x_m)
    with pytest.raises(grpc.RpcError) as err:
        list(stub.GetPatch(request, timeout=5))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    assert err.value.details().startswith("city_T_ego.translation")
    tiles = maptile_pb2.TilesRequest(city="PIT", city_T_ego=request.city_T_ego, range_m=50.0)
    with pytest.raises(grpc.RpcError) as err:
        list(stub.GetTiles(tiles, timeout=5))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    assert err.value.details().startswith("city_T_ego.translation")


@pytest.mark.parametrize(("name", "value"), [("tx_m", 1e12), ("ty_m", -3e10), ("tz_m", 1e12)])
def test_rest_positions_outside_the_world_are_refused_at_once(server, name, value):
    params = {"city": "PIT", "tx_m": 0.0, "ty_m": 0.0, "range_m": 50.0, name: value}
    with httpx.Client(base_url=server.http_base, timeout=5) as http:  # today: a 55 s stall
        response = http.get("/v1/patch", params=params)
        assert response.status_code == 400, response.text
        assert response.json()["field"] == "city_T_ego.translation"
        assert http.get("/v1/patch", params=dict(params, **{name: 0.0})).status_code == 200


def test_zenoh_positions_outside_the_world_are_refused(server):
    with zenoh.open(zenoh_config("peer", [server.zenoh_endpoint], [], False)) as session:
        time.sleep(0.3)
        payload = _patch_request(3e10).SerializeToString()
        replies = list(session.get(keys.PATCH_QUERYABLE, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None
    assert json.loads(replies[0].err.payload.to_bytes())["field"] == "city_T_ego.translation"


@pytest.fixture(scope="module")
def wide_server(tmp_path_factory):
    """A service that allows a very large range: the work must follow the map, not the square."""
    root = tmp_path_factory.mktemp("wide")
    env = {"PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN, "PRIORMAP_MAPTILE_MAX_RANGE_M": "1e5"}
    with maptile_process(root / "map.zarr", root, env=env, zenoh=False) as mp:
        with MapTileClient(mp.grpc_target, token=TOKEN) as client:
            meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=100)
            client.ingest_traversal(meta, layers)
        yield mp


def test_a_huge_square_costs_what_the_map_holds(wide_server):
    # 4000 x 4000 tiles in the square, 9 in the map: answered in well under the deadline.
    query = PatchQuery(city="PIT", city_T_ego=SE3.identity(), range_m=1e5, max_range_m=1e5)
    with MapTileClient(wide_server.grpc_target, timeout_s=5, retries=0) as client:
        patch = client.get_patch(query)
        assert len({pl.layer.tile for pl in patch.layers}) == 9
        header, _ = client.get_tiles("PIT", SE3.identity(), 1e5, {})
        assert len(header.tiles) == 9
        assert len(client.list_traversals(timeout_s=5)) == 1


def test_tile_selection_runs_outside_the_service_lock(service, monkeypatch):
    from priormap_maptile import reads as reads_module

    meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=50, descriptor_dim=8)
    ingest(service, meta, layers)
    held = []

    def spy(real):
        def run(*args, **kwargs):
            held.append((real.__name__, service.catalog.lock._is_owned()))
            return real(*args, **kwargs)

        return run

    for name in ("select_layers", "tiles_in_range"):
        monkeypatch.setattr(reads_module, name, spy(getattr(reads_module, name)))
    service.get_patch(service.make_query(city="PIT", city_T_ego=SE3.identity(), range_m=60.0))
    service.get_tiles("PIT", SE3.identity(), 60.0, {})
    assert held == [("select_layers", False), ("tiles_in_range", False)]


# ---------------------------------------------------------------- undecodable messages

GARBAGE = b"\x0a\xff\xff\xff\xff\x0f"  # field 1, length-delimited, a length far beyond the bytes


@pytest.mark.parametrize(
    ("method", "streams_in", "streams_out"),
    [
        ("ListTraversals", False, False),
        ("BeginTraversal", False, False),
        ("GetPatch", False, True),
        ("GetTiles", False, True),
        ("PutLayer", True, False),
    ],
)
def test_undecodable_grpc_requests_are_invalid_arguments(server, method, streams_in, streams_out):
    path = f"/priormap.v1.MapTileService/{method}"
    with grpc.insecure_channel(server.grpc_target) as channel:
        factory = {
            (False, False): channel.unary_unary,
            (False, True): channel.unary_stream,
            (True, False): channel.stream_unary,
        }[(streams_in, streams_out)]
        call = factory(path, request_serializer=None, response_deserializer=None)
        request = iter([GARBAGE]) if streams_in else GARBAGE
        with pytest.raises(grpc.RpcError) as err:
            result = call(request, timeout=5, metadata=AUTH)
            if streams_out:
                list(result)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    assert "Traceback" not in server.log()


def test_undecodable_zenoh_queries_are_invalid_arguments(server):
    with zenoh.open(zenoh_config("peer", [server.zenoh_endpoint], [], False)) as session:
        time.sleep(0.3)
        replies = list(session.get(keys.PATCH_QUERYABLE, payload=GARBAGE, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "InvalidArgument" and body["field"] == "request"
    assert "Traceback" not in server.log()


# ---------------------------------------------------------------- inputs whose cost grows with their size


def test_a_differential_fetch_naming_too_many_cached_tiles_is_refused(stub):
    cached = [
        maptile_pb2.CachedTile(key=wire.tile_to_proto(TileKey("PIT", i, 0)), version="v")
        for i in range(70_000)
    ]
    request = maptile_pb2.TilesRequest(
        city="PIT", city_T_ego=wire.se3_to_proto(SE3.identity()), range_m=50.0, cached=cached
    )
    with pytest.raises(grpc.RpcError) as err:
        list(stub.GetTiles(request, timeout=10))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    assert err.value.details().startswith("cached")


@pytest.mark.parametrize(
    "field", ["builder_version", "feature_backend", "pca_basis_version", "reconstruction_backend"]
)
def test_huge_metadata_strings_are_refused(server, stub, field):
    meta, _ = synthetic_traversal(2, city="PIT")
    message = wire.meta_to_proto(meta)
    setattr(message, field, "x" * 100_000)
    with pytest.raises(grpc.RpcError) as err:
        stub.BeginTraversal(maptile_pb2.BeginTraversalRequest(meta=message), timeout=5, metadata=AUTH)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(f"meta.{field}")
