"""Hostile input to a real worker process over gRPC and Zenoh on loopback, with tokens on.

Every refusal keeps its class (bad input: INVALID_ARGUMENT or a `rejected` event naming the field; no
token: UNAUTHENTICATED or a `rejected` event naming `authorization`), and nothing reaches the map.
"""

from __future__ import annotations

import asyncio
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
from priormap.processes import NatsServer
from priormap.v1 import mapbuilder_pb2, mapbuilder_pb2_grpc
from priormap_client.maptile import MapTileClient
from tests.services.mapbuilder.conftest import CAMS
from tests.services.mapbuilder.workers import Worker, start_worker
from tests.support.nats import nats_server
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

    def submit(self, payload: bytes | str, attachment: bytes | None = None) -> None:
        """A submission as a client should send a command: congestion control BLOCK, never dropped."""
        block = zenoh.CongestionControl.BLOCK
        self.session.put(keys.JOB_SUBMIT, payload, attachment=attachment, congestion_control=block)

    def serving(self) -> bool:
        reply = health_pb2_grpc.HealthStub(self.channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=10
        )
        return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


@pytest.fixture(scope="module")
def node(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Node]:
    tmp = tmp_path_factory.mktemp("hostile")
    with nats_server(tmp) as nats, maptile_process(tmp / "map.zarr", tmp / "logs", zenoh=False) as mp:
        worker = start_worker(
            "hw",
            nats.url,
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


# ---------------------------------------------------------------- findings 7 and 10


def _submission(log_dir: Path, request_id: str, **extra: Any) -> bytes:
    options = {"reconstruction": "oracle", "cameras": list(CAMS), "frames_per_chunk": 3}
    body = {"log_dir": str(log_dir), "request_id": request_id, "options": options, **extra}
    return json.dumps(body).encode()


def _rejected(node: Node, request_id: str) -> dict[str, Any]:
    return node.event(lambda e: e.get("kind") == "rejected" and e.get("request_id") == request_id)


def _accepted(node: Node, request_id: str) -> dict[str, Any]:
    return node.event(lambda e: e.get("kind") == "accepted" and e.get("request_id") == request_id)


def _jobs(node: Node) -> list[mapbuilder_pb2.Job]:
    return list(node.stub.ListJobs(mapbuilder_pb2.ListJobsRequest(), timeout=10, metadata=READ_AUTH).jobs)


def test_every_submission_path_needs_the_submit_token(node: Node, log_dirs: list[Path]) -> None:
    before = node.traversals()
    node.submit(_submission(log_dirs[0], "no-token"))
    node.submit(_submission(log_dirs[0], "wrong"), attachment=b"Bearer guess")
    node.submit(_submission(log_dirs[0], "read-token"), attachment=f"Bearer {READ_TOKEN}".encode())
    for request_id in ("no-token", "wrong", "read-token"):
        event = _rejected(node, request_id)
        assert event["code"] == "UNAUTHENTICATED" and event["error"]["field"] == "authorization", event
    request = mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log_dirs[0]), options=OPTIONS)
    code, _ = _code(node.stub.SubmitTraversal, request, timeout=10, metadata=READ_AUTH)
    assert code == grpc.StatusCode.UNAUTHENTICATED
    assert not _jobs(node)
    node.submit(_submission(log_dirs[0], "signed"), attachment=f"Bearer {SUBMIT_TOKEN}".encode())
    job_id = _accepted(node, "signed")["job_id"]
    assert [j.job_id for j in _jobs(node)] == [job_id]
    code, _ = _code(node.stub.CancelJob, mapbuilder_pb2.CancelJobRequest(job_id=job_id), timeout=10)
    assert code == grpc.StatusCode.UNAUTHENTICATED
    done = node.event(lambda e: e.get("job_id") == job_id and e.get("kind") in ("succeeded", "failed"), 90)
    assert done["kind"] == "succeeded", done
    assert node.traversals() == before | {log_dirs[0].name}


@pytest.mark.parametrize(
    ("request_id", "payload", "field_name"),
    [
        ("unknown-option", {"options": {"colour": "red"}}, "colour"),
        ("string-number", {"options": {"frames_per_chunk": "3"}}, "frames_per_chunk"),
        ("bool-number", {"options": {"max_frames": True}}, "max_frames"),
        ("cameras-number", {"options": {"cameras": 5}}, "cameras"),
        ("nan-noise", {"options": {"oracle_noise_rel": float("nan")}}, "oracle_noise_rel"),
        ("options-list", {"options": [1, 2]}, "options"),
        ("log-dir-number", {"log_dir": 7}, "log_dir"),
        ("unknown-key", {"token": "x"}, "token"),
        ("nul-log-dir", {"log_dir": "/data/a\x00b"}, "log_dir"),
        ("surrogate-log-dir", {"log_dir": "/data/\ud800"}, "log_dir"),
    ],
)
def test_a_malformed_zenoh_submission_is_rejected_by_field(
    node: Node, log_dirs: list[Path], request_id: str, payload: dict[str, Any], field_name: str
) -> None:
    body = {"log_dir": str(log_dirs[1]), "request_id": request_id, **payload}
    node.submit(json.dumps(body), attachment=f"Bearer {SUBMIT_TOKEN}".encode())
    event = _rejected(node, request_id)
    assert event["code"] == "INVALID_ARGUMENT" and event["error"]["field"] == field_name, event


def test_the_submission_loop_outlives_any_message(node: Node, log_dirs: list[Path]) -> None:
    auth = f"Bearer {SUBMIT_TOKEN}".encode()
    oversized = b'{"request_id": "big", "x": "' + b"a" * 70_000 + b'"}'
    for payload in (b"\xff\xfe", b"[1, 2]", b"null", b"{", oversized):
        node.submit(payload, attachment=auth)
    broken = _submission(log_dirs[1], "still-alive", options={"colour": 1})
    node.submit(broken, attachment=auth)
    assert _rejected(node, "still-alive")["error"]["field"] == "colour"
    node.submit(_submission(log_dirs[1], "after"), attachment=auth)
    job_id = _accepted(node, "after")["job_id"]
    assert job_id in {j.job_id for j in _jobs(node)}
    big = node.event(lambda e: e.get("kind") == "rejected" and "bytes" in e["error"]["message"])
    assert big["code"] == "INVALID_ARGUMENT" and big["error"]["field"] == "payload"
    assert node.serving()
    assert "Traceback" not in node.worker.log.read_text(errors="replace")


def test_health_says_not_serving_when_the_submission_thread_is_gone(tmp_path: Path, nats: NatsServer) -> None:
    from priormap_mapbuilder.grpc_server import follow_health, start_grpc_server
    from priormap_mapbuilder.settings import MapBuilderSettings
    from priormap_mapbuilder.worker import MapBuilderService
    from priormap_mapbuilder.zenoh_adapter import ZenohAdapter
    from tests.support.procs import free_port

    settings = MapBuilderSettings(
        nats_url=nats.url,
        data_roots=[str(tmp_path)],
        grpc_port=0,
        zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
    )

    async def status(target: str) -> int:
        async with grpc.aio.insecure_channel(target) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            reply = await stub.Check(health_pb2.HealthCheckRequest(), timeout=10)
            return int(reply.status)

    async def scenario() -> list[int]:
        service = MapBuilderService(settings)
        adapter = ZenohAdapter(service)
        await asyncio.to_thread(adapter.start)
        server, port, health = await start_grpc_server(service)
        stop = asyncio.Event()
        watch = asyncio.create_task(follow_health(health, lambda: adapter.alive, stop, 0.1))
        seen = [await status(f"127.0.0.1:{port}")]
        try:
            adapter._inbox.put(None)  # the submission thread ends, as it would on a crash
            deadline = time.monotonic() + 15
            while seen[-1] == health_pb2.HealthCheckResponse.SERVING and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
                seen.append(await status(f"127.0.0.1:{port}"))
        finally:
            stop.set()
            await watch
            await server.stop(0)
            await asyncio.to_thread(adapter.close)
            await asyncio.to_thread(service.close)
        return seen

    seen = asyncio.run(scenario())
    assert seen[0] == health_pb2.HealthCheckResponse.SERVING
    assert seen[-1] == health_pb2.HealthCheckResponse.NOT_SERVING


class _StalledLink:
    """A session whose puts hang until `release` is set, as towards a peer that stopped reading."""

    def __init__(self, session: Any, release: threading.Event) -> None:
        self._session, self._release = session, release

    def put(self, *args: Any, **kwargs: Any) -> None:
        self._release.wait(30)
        self._session.put(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


def test_a_stalled_event_link_stalls_neither_callbacks_nor_submissions(
    world: Path, log_dirs: list[Path], nats: NatsServer
) -> None:
    from priormap_mapbuilder.settings import MapBuilderSettings
    from priormap_mapbuilder.worker import MapBuilderService
    from priormap_mapbuilder.zenoh_adapter import ZenohAdapter
    from tests.support.procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = MapBuilderSettings(
        nats_url=nats.url, data_roots=[str(world)], grpc_port=0, zenoh_listen=[endpoint]
    )
    service = MapBuilderService(settings)
    adapter = ZenohAdapter(service)
    adapter.start()
    release = threading.Event()
    adapter._session = _StalledLink(adapter._session, release)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    events: list[dict[str, Any]] = []
    try:
        with zenoh.open(conf) as session:
            session.declare_subscriber(
                f"{keys.JOB_EVENTS}/**", lambda s: events.append(json.loads(s.payload.to_bytes()))
            )
            time.sleep(1.0)
            block = zenoh.CongestionControl.BLOCK
            for i, log_dir in enumerate(log_dirs[:2]):
                session.put(keys.JOB_SUBMIT, _submission(log_dir, f"r{i}"), congestion_control=block)
            session.put(keys.JOB_SUBMIT, b"{", congestion_control=block)
            deadline = time.monotonic() + 20
            while len(service.list_jobs()) < 2 and time.monotonic() < deadline:
                time.sleep(0.1)
            assert len(service.list_jobs()) == 2  # queued while no event could leave
            assert adapter.alive and not events
            release.set()
            deadline = time.monotonic() + 20
            while (
                not {"r0", "r1", ""} <= {e.get("request_id") for e in events} and time.monotonic() < deadline
            ):
                time.sleep(0.1)
            answers = {
                e.get("request_id"): e["kind"] for e in events if e.get("kind") in ("accepted", "rejected")
            }
            assert answers == {"r0": "accepted", "r1": "accepted", "": "rejected"}, events
    finally:
        release.set()
        adapter.close()
        service.close()
