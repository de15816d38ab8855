"""Hostile input to a real worker process over gRPC and Zenoh on loopback, with tokens on.

Every refusal keeps its class (bad input: INVALID_ARGUMENT or a `rejected` event naming the field; no
token: UNAUTHENTICATED or a `rejected` event naming `authorization`), and nothing reaches the map.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import pytest
import zenoh
from grpc_health.v1 import health_pb2, health_pb2_grpc

from priormap import keys
from priormap.v1 import mapbuilder_pb2, mapbuilder_pb2_grpc
from priormap_client.maptile import MapTileClient
from tests.mapbuilder.conftest import CAMS
from tests.mapbuilder.workers import Worker, start_worker
from tests.support.procs import maptile_process, stop_process

SUBMIT_TOKEN = "submit-secret"
READ_TOKEN = "read-secret"
SUBMIT_AUTH = (("authorization", f"Bearer {SUBMIT_TOKEN}"),)
READ_AUTH = (("authorization", f"Bearer {READ_TOKEN}"),)
OPTIONS = mapbuilder_pb2.IngestOptions(reconstruction="oracle", cameras=list(CAMS), frames_per_chunk=3)
METHODS = ("SubmitTraversal", "GetJob", "ListJobs", "CancelJob")
CORRUPT = b"\xff\xff\xff\xff\x0f"  # a varint that never ends: no message parses from it


@dataclass
class Node:
    worker: Worker
    maptile_target: str
    stub: mapbuilder_pb2_grpc.MapBuilderServiceStub
    channel: grpc.Channel
    session: Any = None
    events: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def event(self, predicate: Any, timeout_s: float = 20.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                found = next((e for e in self.events if predicate(e)), None)
            if found is not None:
                return found
            time.sleep(0.05)
        raise TimeoutError(f"no such event; log:\n{self.worker.log.read_text(errors='replace')}")

    def traversals(self) -> set[str]:
        with MapTileClient(self.maptile_target) as client:
            return {t.meta.traversal_id for t in client.list_traversals()}

    def serving(self) -> bool:
        reply = health_pb2_grpc.HealthStub(self.channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=10
        )
        return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


@pytest.fixture(scope="module")
def node(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Node]:
    tmp = tmp_path_factory.mktemp("hostile")
    with maptile_process(tmp / "map.zarr", tmp / "logs", zenoh=False) as mp:
        worker = start_worker(
            "hw",
            tmp / "jobs",
            [world],
            mp.grpc_target,
            tmp,
            env={
                "PRIORMAP_MAPBUILDER_SUBMIT_TOKEN": SUBMIT_TOKEN,
                "PRIORMAP_MAPBUILDER_READ_TOKEN": READ_TOKEN,
            },
        )
        channel = grpc.insecure_channel(worker.target)
        n = Node(worker, mp.grpc_target, mapbuilder_pb2_grpc.MapBuilderServiceStub(channel), channel)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([worker.zenoh_endpoint]))

        def on_event(sample: zenoh.Sample) -> None:
            with n.lock:
                n.events.append(json.loads(sample.payload.to_bytes()))

        try:
            with zenoh.open(conf) as session:
                sub = session.declare_subscriber(f"{keys.JOB_EVENTS}/**", on_event)
                n.session = session
                time.sleep(1.0)  # let the peers connect
                yield n
                sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub leaves it untyped
        finally:
            channel.close()
            stop_process(worker.proc)


def _code(call: Any, *args: Any, **kwargs: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as err:
        call(*args, **kwargs)
    return err.value.code(), err.value.details() or ""


# ---------------------------------------------------------------- finding 5


def test_undecodable_request_bytes_are_invalid_argument(node: Node) -> None:
    for method in METHODS:
        raw = node.channel.unary_unary(f"/priormap.v1.MapBuilderService/{method}")
        code, details = _code(raw, CORRUPT, timeout=10, metadata=SUBMIT_AUTH)
        assert code == grpc.StatusCode.INVALID_ARGUMENT, (method, code, details)
        assert details.startswith("request: "), details
    assert node.serving()
    assert "Traceback" not in node.worker.log.read_text(errors="replace")


@pytest.mark.parametrize(
    ("suffix", "needle"),
    [
        ("/a\x00b", "NUL"),
        ("/" + "a" * 300, "cannot be opened"),  # one component longer than NAME_MAX
        ("/a" * 2100, "bytes long"),  # more than PATH_MAX
    ],
)
def test_log_dir_the_os_cannot_take_is_invalid_argument(
    node: Node, log_dirs: list[Path], suffix: str, needle: str
) -> None:
    request = mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log_dirs[0]) + suffix, options=OPTIONS)
    code, details = _code(node.stub.SubmitTraversal, request, timeout=10, metadata=SUBMIT_AUTH)
    assert code == grpc.StatusCode.INVALID_ARGUMENT and details.startswith("log_dir: "), (code, details)
    assert needle in details
    assert not node.stub.ListJobs(mapbuilder_pb2.ListJobsRequest(), timeout=10, metadata=READ_AUTH).jobs
