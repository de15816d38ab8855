"""Hostile input to a real perception process (and its real map-tile process) over gRPC and REST.

Each bad frame is refused with its own class (INVALID_ARGUMENT / 4xx naming the field), costs its caller
only that frame, and never degrades another vehicle or stalls the event loop.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from priormap.mapformat import TileKey
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.perception_service.frames import _frame
from tests.support.procs import (
    MapTileProcess,
    PerceptionProcess,
    start_maptile,
    start_perception,
    stop_process,
)

CORRUPT = b"\xff\xff\xff\xff\x0f"  # a varint that never ends: no message parses from it
STREAM = "/priormap.v1.PerceptionService/PerceiveStream"
UNARY = "/priormap.v1.PerceptionService/Perceive"


@dataclass
class Stack:
    maptile: MapTileProcess
    perception: PerceptionProcess
    channel: grpc.Channel

    def log(self) -> str:
        return self.perception.log_path.read_text(errors="replace")

    def serving(self, timeout_s: float = 30.0) -> bool:
        reply = health_pb2_grpc.HealthStub(self.channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=timeout_s
        )
        return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    from priormap_perception.model.config import preset
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.train.checkpoint import save_checkpoint

    root: Path = tmp_path_factory.mktemp("hostile-perception")
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    maptile = start_maptile(root / "map.zarr", root, zenoh=False)
    try:
        tiles = [TileKey("SYN", tx, ty) for tx in range(-2, 2) for ty in range(-2, 2)]
        with MapTileClient(maptile.grpc_target) as client:
            meta, layers = synthetic_traversal(0, city="SYN", tiles=tiles, points_per_tile=300)
            client.ingest_traversal(meta, layers)
        perception = start_perception(checkpoint, maptile.grpc_target, root)
        try:
            with grpc.insecure_channel(perception.grpc_target) as channel:
                yield Stack(maptile, perception, channel)
        finally:
            stop_process(perception.proc)
    finally:
        stop_process(maptile.proc)


# ---------------------------------------------------------------- finding 5


def test_undecodable_request_bytes_are_invalid_argument(stack: Stack) -> None:
    with pytest.raises(grpc.RpcError) as err:
        stack.channel.unary_unary(UNARY)(CORRUPT, timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert (err.value.details() or "").startswith("request: ")
    # In a stream, the frames before the corrupt message are answered, then the stream ends with the code.
    good = _frame(1).to_proto().SerializeToString()
    call = stack.channel.stream_stream(STREAM)(iter([good, CORRUPT, good]), timeout=60)
    answers = []
    with pytest.raises(grpc.RpcError) as err:
        answers.extend(call)
    assert len(answers) == 1
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert stack.serving()
    assert "Traceback" not in stack.log()
