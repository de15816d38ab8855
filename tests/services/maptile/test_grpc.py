"""The map-tile service over real gRPC on loopback: a service process, the client SDK, health and
reflection, streaming, deadlines, tokens, message limits and errors that leave the store unchanged."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from priormap import frames, wire
from priormap.errors import FailedPrecondition, NotFound, PermissionDenied
from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap.v1 import common_pb2, maptile_pb2, maptile_pb2_grpc
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

TOKEN = "s3cret-write"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("grpc")
    with maptile_process(
        root / "map.zarr",
        root,
        env={
            "PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN,
            "PRIORMAP_MAPTILE_MAX_MESSAGE_BYTES": str(8 << 20),
            "PRIORMAP_MAPTILE_CHUNK_BYTES": str(1 << 20),
        },
    ) as mp:
        with MapTileClient(mp.grpc_target, token=TOKEN) as client:
            for i in range(3):
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=3000, descriptor_dim=64)
                client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture
def client(server):
    with MapTileClient(server.grpc_target, token=TOKEN, timeout_s=20) as c:
        yield c


def _query(**kw):
    args = dict(city="PIT", city_T_ego=SE3.from_yaw(0.7, np.array([3.0, -4.0, 0.0])), range_m=60.0)
    args.update(kw)
    return PatchQuery(**args)


def _catalog_state(client):
    return sorted((t.meta.traversal_id, t.version) for t in client.list_traversals())


def test_health_and_reflection_list_the_service(server):
    with grpc.insecure_channel(server.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        reply = health.Check(health_pb2.HealthCheckRequest(service="priormap.v1.MapTileService"), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        responses = stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
        )
        names = {s.name for r in responses for s in r.list_services_response.service}
        assert "priormap.v1.MapTileService" in names
        assert "grpc.health.v1.Health" in names


def test_streamed_patch_equals_in_process_retrieval(server, client, tmp_path):
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    patch = client.get_patch(_query())
    # A 60 m query over 3 traversals of 3000-point tiles is several MB: more than one 1 MiB chunk.
    assert patch.nbytes > 3 << 20
    local = MapTileService(MapStore(str(server.log_path.parent / "map.zarr"), create=False))
    try:
        expected = local.get_patch(local.make_query(city="PIT", city_T_ego=_query().city_T_ego, range_m=60.0))
    finally:
        local.close()
    for name, values in expected.columns.items():
        assert np.array_equal(patch.columns[name], values), name
    assert [pl.layer.layer_id for pl in patch.layers] == [pl.layer.layer_id for pl in expected.layers]


def test_patch_over_the_message_limit_is_streamed(server, client):
    # 8 MiB is the configured message limit; a 150 m patch of everything is much larger and still arrives.
    patch = client.get_patch(_query(range_m=150.0))
    assert patch.nbytes > 8 << 20
    assert len({pl.layer.traversal_id for pl in patch.layers}) == 3


def test_deadline_is_honoured(server, client):
    from priormap_client import ServiceUnavailable

    with pytest.raises(ServiceUnavailable) as err:
        client.get_patch(_query(range_m=150.0), timeout_s=0.001)
    assert err.value.field == "DEADLINE_EXCEEDED"


def test_writes_require_the_token(server):
    meta, layers = synthetic_traversal(9, city="PIT", points_per_tile=10)
    before = None
    with MapTileClient(server.grpc_target, token=TOKEN) as good:
        before = _catalog_state(good)
    with MapTileClient(server.grpc_target) as anonymous:
        with pytest.raises(PermissionDenied):
            anonymous.begin_traversal(meta)
        with pytest.raises(PermissionDenied):
            anonymous.delete_traversal("trav-0000")
        # reads need no token unless configured
        assert len(anonymous.list_traversals()) == 3
    with MapTileClient(server.grpc_target, token="wrong") as wrong, pytest.raises(PermissionDenied):
        wrong.ingest_traversal(meta, layers)
    with MapTileClient(server.grpc_target, token=TOKEN) as good:
        assert _catalog_state(good) == before


def _bad_points(n=10, **replace):
    rng = np.random.default_rng(0)
    cols = dict(
        xyz_city=(rng.random((n, 3)) * 10 + 5).astype(np.float32),
        confidence=np.full(n, 0.9, np.float16),
        rgb=np.zeros((n, 3), np.uint8),
        descriptor=np.zeros((n, 64), np.float16),
    )
    cols.update(replace)
    return cols


def _raw_put(channel, session, cols, point_count=None, tile=(0, 0)):
    stub = maptile_pb2_grpc.MapTileServiceStub(channel)
    n = point_count if point_count is not None else len(cols["xyz_city"])
    header = maptile_pb2.LayerHeader(
        session_id=session,
        tile=common_pb2.TileKey(city="PIT", tx=tile[0], ty=tile[1]),
        point_count=n,
        columns=[frames.column_spec(k, v) for k, v in cols.items()],
    )
    chunks = [maptile_pb2.PutLayerChunk(header=header)]
    chunks += [maptile_pb2.PutLayerChunk(data=c) for c in frames.iter_column_chunks(cols)]
    return stub.PutLayer(iter(chunks), timeout=10, metadata=(("authorization", f"Bearer {TOKEN}"),))


@pytest.mark.parametrize(
    ("cols", "count", "field"),
    [
        (_bad_points(descriptor=np.zeros((10, 32), np.float16)), None, "columns.descriptor"),
        (_bad_points(confidence=np.full(10, 0.9, np.float32)), None, "columns.confidence"),
        (_bad_points(), 12, "layer"),  # fewer bytes than declared: incomplete
        (_bad_points(xyz_city=np.full((10, 3), np.nan, np.float32)), None, "xyz_city"),
        (_bad_points(xyz_city=np.full((10, 3), np.inf, np.float32)), None, "xyz_city"),
        (_bad_points(xyz_city=np.full((10, 3), 75.0, np.float32)), None, "xyz_city"),  # outside tile (0, 0)
        (_bad_points(confidence=np.full(10, 1.5, np.float16)), None, "confidence"),
        (_bad_points(), 0, "point_count"),
    ],
)
def test_bad_layers_are_rejected_and_change_nothing(server, client, cols, count, field):
    before = _catalog_state(client)
    meta, _ = synthetic_traversal(42, city="PIT")
    session = client.begin_traversal(meta)
    with grpc.insecure_channel(server.grpc_target) as channel, pytest.raises(grpc.RpcError) as err:
        _raw_put(channel, session, cols, count)
    assert err.value.code() in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION)
    assert err.value.details().startswith(field), err.value.details()
    # Nothing committed; committing the empty session fails; the catalog is unchanged.
    with pytest.raises(FailedPrecondition):
        client.commit_traversal(session, [])
    client.abort_traversal(session)
    assert _catalog_state(client) == before


def test_oversized_message_is_refused(server, client):
    before = _catalog_state(client)
    meta, _ = synthetic_traversal(43, city="PIT")
    session = client.begin_traversal(meta)
    n = 20000
    cols = _bad_points(n)
    cols["xyz_city"] = (np.random.default_rng(1).random((n, 3)) * 10).astype(np.float32)
    stub_chunks = [
        maptile_pb2.PutLayerChunk(
            header=maptile_pb2.LayerHeader(
                session_id=session,
                tile=common_pb2.TileKey(city="PIT", tx=0, ty=0),
                point_count=n,
                columns=[frames.column_spec(k, v) for k, v in cols.items()],
            )
        )
    ]
    # One 20 MB chunk: beyond the 8 MiB limit.
    big = np.concatenate([cols["descriptor"]] * 8).view(np.uint8).tobytes()
    stub_chunks.append(maptile_pb2.PutLayerChunk(data=common_pb2.ColumnChunk(column="descriptor", data=big)))
    with grpc.insecure_channel(
        server.grpc_target, options=[("grpc.max_send_message_length", 64 << 20)]
    ) as ch:
        stub = maptile_pb2_grpc.MapTileServiceStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            stub.PutLayer(iter(stub_chunks), timeout=10, metadata=(("authorization", f"Bearer {TOKEN}"),))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    client.abort_traversal(session)
    assert _catalog_state(client) == before


def test_bad_requests_name_the_field(server, client):
    with pytest.raises(NotFound) as nf:
        client.get_patch(_query(city="ATX"))
    assert nf.value.field == "city"
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = maptile_pb2_grpc.MapTileServiceStub(channel)
        pose = wire.se3_to_proto(SE3.identity())
        pose.rotation_row_major[1] = 0.5  # not a rotation
        with pytest.raises(grpc.RpcError) as err:
            list(stub.GetPatch(maptile_pb2.PatchRequest(city="PIT", city_T_ego=pose, range_m=10), timeout=5))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details().startswith("city_T_ego.rotation")
        for r in (-5.0, 0.0, 1e9, float("nan")):
            with pytest.raises(grpc.RpcError) as err:
                list(
                    stub.GetPatch(
                        maptile_pb2.PatchRequest(
                            city="PIT", city_T_ego=wire.se3_to_proto(SE3.identity()), range_m=r
                        ),
                        timeout=5,
                    )
                )
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert err.value.details().startswith("range_m")
    with pytest.raises(NotFound) as nf:
        client.delete_traversal("no-such-traversal")
    assert nf.value.field == "traversal_id"
    with pytest.raises(NotFound):
        client.commit_traversal("no-such-session", [])
    meta, _ = synthetic_traversal(44, city="PIT")
    session = client.begin_traversal(meta)
    with pytest.raises(FailedPrecondition) as fp:
        client.commit_traversal(session, ["layer-that-was-never-written"])
    assert fp.value.field == "layer_ids"
    client.abort_traversal(session)


def test_reingest_replaces_atomically_and_delete_is_immediate(server, client):
    meta, layers = synthetic_traversal(5, city="PIT", points_per_tile=500)
    client.ingest_traversal(meta, layers)
    first = client.get_patch(_query())
    ids_first = {pl.layer.layer_id for pl in first.layers if pl.layer.traversal_id == meta.traversal_id}
    assert ids_first
    # Re-ingest with fewer tiles: old layers are replaced, not duplicated.
    smaller = {k: v for k, v in layers.items() if k.tx == 0}
    client.ingest_traversal(meta, smaller)
    second = client.get_patch(_query())
    mine = [pl for pl in second.layers if pl.layer.traversal_id == meta.traversal_id]
    assert {pl.layer.layer_id for pl in mine}.isdisjoint(ids_first)
    assert {pl.layer.tile for pl in mine} <= set(smaller)
    assert sum(1 for t in client.list_traversals() if t.meta.traversal_id == meta.traversal_id) == 1
    client.delete_traversal(meta.traversal_id)
    third = client.get_patch(_query())
    assert meta.traversal_id not in {pl.layer.traversal_id for pl in third.layers}
    assert meta.traversal_id not in {t.meta.traversal_id for t in client.list_traversals()}
