"""Arrow Flight, the bulk path beside gRPC, against a real service process on loopback: the patch is
exactly the gRPC one, the read token is checked as gRPC checks it, and bad tickets and streams are
refused with the error of the right class."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from pyarrow import flight

from priormap import arrow_patch, wire
from priormap.errors import FailedPrecondition, InvalidArgument, PermissionDenied
from priormap.geometry import SE3
from priormap.retrieval import Patch, PatchQuery
from priormap.v1 import maptile_pb2
from priormap_client import MapTileClient
from priormap_client.flight import FlightPatchClient, translate_flight
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

WRITE, READ = "flight-write", "flight-read"
POSE = SE3.from_yaw(0.7, np.array([3.0, -4.0, 0.0]))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("flight")
    env = {
        "PRIORMAP_MAPTILE_WRITE_TOKEN": WRITE,
        "PRIORMAP_MAPTILE_READ_TOKEN": READ,
        "PRIORMAP_MAPTILE_CHUNK_BYTES": str(64 << 10),  # many gRPC frames per layer
        "PRIORMAP_MAPTILE_DESCRIPTOR_DIM": "16",
    }
    with maptile_process(root / "map.zarr", root, env=env, zenoh=False, flight=True) as mp:
        with MapTileClient(mp.grpc_target, token=WRITE) as client:
            for i in range(3):
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=2000, descriptor_dim=16)
                client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture(scope="module")
def clients(server):
    with (
        MapTileClient(server.grpc_target, token=READ, timeout_s=20) as grpc_client,
        FlightPatchClient(server.flight_location, token=READ, timeout_s=20) as flight_client,
    ):
        yield grpc_client, flight_client


def _same(got: Patch, want: Patch) -> None:
    assert got.columns.keys() == want.columns.keys()
    for name, values in want.columns.items():
        assert got.columns[name].dtype == values.dtype and got.columns[name].shape == values.shape, name
        assert np.array_equal(got.columns[name], values), name
        assert got.columns[name].flags.writeable, name
    assert [(p.layer.layer_id, p.layer.covers, p.row_offset, p.point_count) for p in got.layers] == [
        (p.layer.layer_id, p.layer.covers, p.row_offset, p.point_count) for p in want.layers
    ]
    assert (got.merged, got.excluded_traversal_ids, got.tiles_considered) == (
        want.merged,
        want.excluded_traversal_ids,
        want.tiles_considered,
    )


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"range_m": 150.0},  # every layer of every tile
        {"merge_voxel_m": 0.2},  # assembled before it is sent
        {"current_log_id": "log-0001", "columns": ("xyz_ego", "traversal_count", "first_seen_ns")},
        {"city_T_ego": SE3.from_yaw(0.0, np.array([4000.0, 4000.0, 0.0]))},  # no points at all
    ],
)
def test_flight_patch_equals_the_grpc_patch_exactly(clients, extra):
    grpc_client, flight_client = clients
    query = PatchQuery(**{"city": "PIT", "city_T_ego": POSE, "range_m": 60.0, **extra})
    want = grpc_client.get_patch(query)
    got = flight_client.get_patch(query)
    _same(got, want)
    if not extra:
        assert got.point_count > 0 and len(got.layers) > 1


@pytest.mark.parametrize("token", ["", "wrong", WRITE])
def test_flight_refuses_a_missing_or_wrong_read_token(server, token):
    query = PatchQuery(city="PIT", city_T_ego=POSE, range_m=30.0)
    with (
        FlightPatchClient(server.flight_location, token=token, timeout_s=10) as client,
        pytest.raises(PermissionDenied) as err,
    ):
        client.get_patch(query)
    assert err.value.field == "authorization" and "read token" in err.value.message
    with (  # what gRPC answers to the same token
        MapTileClient(server.grpc_target, token=token, timeout_s=10, retries=0) as grpc_client,
        pytest.raises(PermissionDenied),
    ):
        grpc_client.get_patch(query)


def _do_get(server, ticket: bytes) -> Exception:
    with flight.FlightClient(server.flight_location) as raw:
        options = flight.FlightCallOptions(headers=[(b"authorization", f"Bearer {READ}".encode())])
        with pytest.raises(flight.FlightError) as err:
            raw.do_get(flight.Ticket(ticket), options).read_all()
    assert "Traceback" not in str(err.value)  # the error is the service's, not a Python trace
    return translate_flight(err.value)


def test_bad_tickets_are_invalid_arguments_naming_the_field(server):
    error = _do_get(server, b"\xff\xff not protobuf")
    assert isinstance(error, InvalidArgument) and error.field == "ticket"
    request = wire.query_to_proto(PatchQuery(city="PIT", city_T_ego=POSE, range_m=30.0))
    request.range_m = 1e6
    error = _do_get(server, request.SerializeToString())
    assert isinstance(error, InvalidArgument) and error.field == "range_m"
    request.range_m, request.layer_policy = 30.0, 99
    error = _do_get(server, request.SerializeToString())
    assert isinstance(error, InvalidArgument) and error.field == "layer_policy"


def _local_patch(n=7, d=0):
    rng = np.random.default_rng(n)
    return Patch(
        {
            "xyz_ego": rng.normal(size=(n, 3)).astype(np.float32),
            "confidence": rng.random(n).astype(np.float16),
            "descriptor": np.zeros((n, d), np.float16),
            "traversal_count": rng.integers(1, 9, n).astype(np.uint32),
        },
        tiles_considered=1,
    )


def test_batches_round_trip_exactly_and_bad_streams_are_refused(monkeypatch):
    patch = _local_patch()
    schema = arrow_patch.patch_schema(wire.patch_header(patch))
    monkeypatch.setattr(arrow_patch, "BATCH_BYTES", 40)  # several sliced batches
    batches = list(arrow_patch.record_batches(schema, patch.columns))
    assert len(batches) > 1
    _same(arrow_patch.patch_from_batches(schema, batches), patch)
    with pytest.raises(FailedPrecondition):
        arrow_patch.patch_from_batches(schema, batches[:-1])  # rows missing
    with pytest.raises(InvalidArgument):
        arrow_patch.patch_from_batches(schema, [*batches, batches[-1]])  # rows twice
    with pytest.raises(FailedPrecondition):
        arrow_patch.patch_from_batches(schema.remove_metadata(), batches)  # no header
    other = schema.set(0, pa.field("xyz_ego", pa.list_(pa.float64(), 3), nullable=False))
    other = other.with_metadata(schema.metadata)
    with pytest.raises(FailedPrecondition):
        arrow_patch.patch_from_batches(other, batches)  # not the declared columns
    header = maptile_pb2.PatchHeader.FromString(schema.metadata[arrow_patch.PATCH_HEADER_KEY])
    header.columns[0].dtype = "complex1024"
    bad = schema.with_metadata({arrow_patch.PATCH_HEADER_KEY: header.SerializeToString()})
    with pytest.raises(InvalidArgument):
        arrow_patch.patch_from_batches(bad, batches)  # an unknown dtype
