"""Layer uploads under hostile or broken streams, against a real service process on loopback.

Memory follows the bytes that arrive, not the sizes a header declares; uploads are capped per
server and per session; a stream that breaks leaves its session as if the layer had never started.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from priormap import frames, wire
from priormap.mapformat import MAX_LAYER_POINTS, TileKey
from priormap.v1 import common_pb2, maptile_pb2, maptile_pb2_grpc
from priormap_client import MapTileClient, ServiceUnavailable
from priormap_maptile.synthetic import synthetic_tile_layer, synthetic_traversal
from tests.support.procs import maptile_process

TOKEN = "upload-write"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
MAX_MESSAGE = 6 << 20  # above the client's 4 MiB chunks
BUDGET = 64 << 20  # bytes of layer data the server buffers over all uploads in progress
BIG = 400_000  # points: 58 MB declared at D = 64, within the budget


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("uploads")
    env = {
        "PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN,
        "PRIORMAP_MAPTILE_MAX_MESSAGE_BYTES": str(MAX_MESSAGE),
        "PRIORMAP_MAPTILE_CHUNK_BYTES": str(1 << 20),
        "PRIORMAP_MAPTILE_MAX_UPLOADS": "4",
        "PRIORMAP_MAPTILE_MAX_UPLOADS_PER_SESSION": "2",
        "PRIORMAP_MAPTILE_UPLOAD_BUFFER_BYTES": str(BUDGET),
    }
    with maptile_process(root / "map.zarr", root, env=env, zenoh=False) as mp:
        yield mp


@pytest.fixture
def client(server):
    with MapTileClient(server.grpc_target, token=TOKEN, timeout_s=30) as c:
        yield c


@pytest.fixture
def stub(server):
    with grpc.insecure_channel(
        server.grpc_target, options=[("grpc.max_send_message_length", 64 << 20)]
    ) as channel:
        yield maptile_pb2_grpc.MapTileServiceStub(channel)


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def _header(session, tile, point_count, descriptor_dim=64):
    points = synthetic_tile_layer(tile, 1, descriptor_dim, np.random.default_rng(0))
    return maptile_pb2.PutLayerChunk(
        header=maptile_pb2.LayerHeader(
            session_id=session,
            tile=wire.tile_to_proto(tile),
            point_count=point_count,
            columns=[frames.column_spec(k, v) for k, v in points.columns().items()],
        )
    )


class HeldStream:
    """A PutLayer stream that sends `chunks`, then waits until released (or sends `after` first)."""

    def __init__(self, stub, chunks, after=()):
        self.release = threading.Event()
        self.sent_all = threading.Event()
        self._chunks, self._after = list(chunks), list(after)
        self.future = stub.PutLayer.future(self._messages(), timeout=60, metadata=AUTH)

    def _messages(self):
        yield from self._chunks
        self.sent_all.set()
        self.release.wait(30)
        yield from self._after

    def close(self):
        self.future.cancel()
        self.release.set()


def _session(client, index):
    meta, _ = synthetic_traversal(index, city="PIT", points_per_tile=10)
    return meta, client.begin_traversal(meta)


def _layer_chunks(session, tile, points):
    return list(wire.put_layer_chunks(session, tile, points, chunk_bytes=1 << 20))


def _wait_open_uploads(server, count, timeout_s=10.0):
    """Wait until the server reports `count` uploads in progress (its metrics)."""
    import httpx

    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=server.http_base, timeout=5) as http:
        while time.monotonic() < deadline:
            for line in http.get("/metrics").text.splitlines():
                if line.startswith("priormap_maptile_open_uploads ") and float(line.split()[1]) == count:
                    return
            time.sleep(0.05)
    raise AssertionError(f"the server never had {count} uploads open")


# ------------------------------------------------------------------ memory and limits


def test_idle_headers_allocate_nothing(server, client, stub):
    """Three headers declaring 58 MB each and sending no data: memory stays flat (it grew by 174 MB)."""
    before = _rss_bytes(server.proc.pid)
    streams = []
    try:
        for index in range(3):
            _, session = _session(client, 100 + index)
            streams.append(HeldStream(stub, [_header(session, TileKey("PIT", 0, 0), BIG)]))
        _wait_open_uploads(server, 3)
        grown = _rss_bytes(server.proc.pid) - before
        assert grown < 50 << 20, f"server grew by {grown >> 20} MB for three idle headers"
    finally:
        for stream in streams:
            stream.close()
    _wait_open_uploads(server, 0)


def _refused(future):
    with pytest.raises(grpc.RpcError) as err:
        future.result(timeout=20)
    return err.value


def test_a_layer_over_the_buffer_budget_is_resource_exhausted(client, stub):
    _, session = _session(client, 110)
    error = _refused(
        stub.PutLayer.future(
            iter([_header(session, TileKey("PIT", 0, 0), MAX_LAYER_POINTS)]), timeout=20, metadata=AUTH
        )
    )
    assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, error.details()
    assert error.details().startswith("point_count")
    client.abort_traversal(session)


def test_a_header_declaring_other_columns_than_the_map_stores_is_invalid(client, stub):
    _, session = _session(client, 111)
    header = _header(session, TileKey("PIT", 0, 0), 10, descriptor_dim=32)  # the map stores 64
    error = _refused(stub.PutLayer.future(iter([header]), timeout=20, metadata=AUTH))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT, error.details()
    assert error.details().startswith("columns.descriptor")
    client.abort_traversal(session)


def test_uploads_are_capped_per_session_and_per_server(server, client, stub):
    _, first = _session(client, 111)
    _, second = _session(client, 112)
    _, third = _session(client, 113)
    streams = [
        HeldStream(stub, [_header(session, TileKey("PIT", tx, 0), 10)])
        for session in (first, second)
        for tx in (0, 1)
    ]
    try:
        _wait_open_uploads(server, 4)
        per_session = _refused(
            stub.PutLayer.future(iter([_header(first, TileKey("PIT", 2, 0), 10)]), timeout=20, metadata=AUTH)
        )
        assert per_session.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, per_session.details()
        per_server = _refused(
            stub.PutLayer.future(iter([_header(third, TileKey("PIT", 0, 0), 10)]), timeout=20, metadata=AUTH)
        )
        assert per_server.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, per_server.details()
    finally:
        for stream in streams:
            stream.close()
    _wait_open_uploads(server, 0)
    # Every slot is free again: a full traversal goes through in each session.
    for session in (first, second, third):
        client.abort_traversal(session)
    meta, layers = synthetic_traversal(114, city="PIT", points_per_tile=100)
    client.ingest_traversal(meta, layers)


def test_data_over_the_buffer_budget_is_resource_exhausted(server, client, stub):
    tile = TileKey("PIT", 0, 0)
    points = synthetic_tile_layer(tile, BIG, 64, np.random.default_rng(1))
    chunks = _layer_chunks("", tile, points)
    _, first = _session(client, 115)
    _, second = _session(client, 116)
    data = chunks[1:]
    half = len(data) * 2 // 3  # 2/3 of 58 MB in each upload: the second passes the 64 MB budget
    held = HeldStream(stub, [_header(first, tile, BIG), *data[:half]])
    try:
        assert held.sent_all.wait(20)
        _wait_open_uploads(server, 1)
        error = _refused(
            stub.PutLayer.future(iter([_header(second, tile, BIG), *data[:half]]), timeout=20, metadata=AUTH)
        )
        assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, error.details()
    finally:
        held.close()
    _wait_open_uploads(server, 0)
    for session in (first, second):
        client.abort_traversal(session)


# ------------------------------------------------------------------ broken streams


def _retry_and_commit(client, meta, session, tile, points):
    """A retry of the tile in the same session works, and the session commits exactly that layer."""
    layer_id = client.put_layer(session, tile, points)
    info = client.commit_traversal(session, [layer_id])
    assert info.point_count == points.point_count
    client.delete_traversal(meta.traversal_id)


def test_a_cancelled_upload_leaves_the_session_as_before(server, client, stub):
    tile = TileKey("PIT", 0, 0)
    points = synthetic_tile_layer(tile, 20_000, 64, np.random.default_rng(2))
    meta, session = _session(client, 120)
    chunks = _layer_chunks(session, tile, points)
    held = HeldStream(stub, chunks[:2])  # header and part of the data, then silence
    assert held.sent_all.wait(10)
    _wait_open_uploads(server, 1)
    held.close()
    _retry_and_commit(client, meta, session, tile, points)


def test_an_oversized_message_leaves_the_session_as_before(server, client, stub):
    tile = TileKey("PIT", 0, 0)
    points = synthetic_tile_layer(tile, 60_000, 64, np.random.default_rng(3))
    meta, session = _session(client, 121)
    chunks = _layer_chunks(session, tile, points)
    big = common_pb2.ColumnChunk(column="descriptor", data=points.descriptor.tobytes())  # 7.7 MB
    assert big.ByteSize() > MAX_MESSAGE
    for tail in ([], chunks[1:3]):  # the big message first, or after some data
        error = _refused(
            stub.PutLayer.future(
                iter([chunks[0], *tail, maptile_pb2.PutLayerChunk(data=big)]), timeout=20, metadata=AUTH
            )
        )
        assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, error.details()
    _wait_open_uploads(server, 0)
    _retry_and_commit(client, meta, session, tile, points)
    assert "Traceback" not in server.log()


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.15, 0.3, 0.6])
def test_a_cancel_while_the_layer_is_written_leaves_the_session_as_before(server, client, stub, delay_s):
    """Cancelled after the last byte: the server may be validating or writing the layer."""
    tile = TileKey("PIT", 0, 0)
    points = synthetic_tile_layer(tile, 150_000, 64, np.random.default_rng(4))
    meta, session = _session(client, 122)
    stream = HeldStream(stub, _layer_chunks(session, tile, points))
    stream.release.set()
    assert stream.sent_all.wait(20)
    time.sleep(delay_s)
    stream.future.cancel()
    _wait_open_uploads(server, 0)
    _retry_and_commit(client, meta, session, tile, points)


def test_open_write_sessions_are_capped(tmp_path):
    env = {"PRIORMAP_MAPTILE_WRITE_TOKEN": TOKEN, "PRIORMAP_MAPTILE_MAX_SESSIONS": "3"}
    with (
        maptile_process(tmp_path / "map.zarr", tmp_path, env=env, zenoh=False) as mp,
        MapTileClient(mp.grpc_target, token=TOKEN) as client,
    ):
        sessions = [_session(client, 130 + i)[1] for i in range(3)]
        with pytest.raises(ServiceUnavailable) as err:  # the client's name for RESOURCE_EXHAUSTED
            _session(client, 133)
        assert err.value.field == "RESOURCE_EXHAUSTED"
        client.abort_traversal(sessions[0])
        meta, layers = synthetic_traversal(134, city="PIT", points_per_tile=20)
        client.ingest_traversal(meta, layers)  # a slot is free again
