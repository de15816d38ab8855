"""Hostile input to a real perception process (and its real map-tile process) over gRPC and REST.

Each bad frame is refused with its own class (INVALID_ARGUMENT / 4xx naming the field), costs its caller
only that frame, and never degrades another vehicle or stalls the event loop.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
import torch
import zenoh
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image

from priormap import keys
from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.tile_events import event_signature
from priormap_client import MapTileClient, ServiceUnavailable
from priormap_client.perception import CameraInput, FrameRequest, PerceptionClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.services.perception.serving.frames import _frame, rest_body
from tests.support.procs import (
    MapTileProcess,
    PerceptionProcess,
    free_port,
    start_maptile,
    start_perception,
    stop_process,
)

CORRUPT = b"\xff\xff\xff\xff\x0f"  # a varint that never ends: no message parses from it
STREAM = "/priormap.v1.PerceptionService/PerceiveStream"
UNARY = "/priormap.v1.PerceptionService/Perceive"
MAX_MESSAGE_BYTES = 4 << 20
MAX_STREAMS = 2
JSON = {"content-type": "application/json"}
EVENT_TOKEN = "event-secret"


@dataclass
class Stack:
    maptile: MapTileProcess
    perception: PerceptionProcess
    channel: grpc.Channel
    zenoh_endpoint: str  # the perception service's

    def log(self) -> str:
        return self.perception.log_path.read_text(errors="replace")

    def serving(self, timeout_s: float = 30.0) -> bool:
        reply = health_pb2_grpc.HealthStub(self.channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=timeout_s
        )
        return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    root: Path = tmp_path_factory.mktemp("hostile-perception")
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    maptile = start_maptile(root / "map.zarr", root, env={"PRIORMAP_MAPTILE_EVENT_TOKEN": EVENT_TOKEN})
    try:
        tiles = [TileKey("SYN", tx, ty) for tx in range(-2, 2) for ty in range(-2, 2)]
        with MapTileClient(maptile.grpc_target) as client:
            meta, layers = synthetic_traversal(0, city="SYN", tiles=tiles, points_per_tile=300)
            client.ingest_traversal(meta, layers)
        zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = {
            "PRIORMAP_PERCEPTION_MAX_MESSAGE_BYTES": str(MAX_MESSAGE_BYTES),
            "PRIORMAP_PERCEPTION_MAX_STREAMS": str(MAX_STREAMS),
            "PRIORMAP_PERCEPTION_MAPTILE_TIMEOUT_S": "3",
            "PRIORMAP_PERCEPTION_EVENT_TOKEN": EVENT_TOKEN,
            "PRIORMAP_PERCEPTION_ZENOH_LISTEN": json.dumps([zenoh_endpoint]),
        }
        perception = start_perception(
            checkpoint, maptile.grpc_target, root, zenoh_connect=maptile.zenoh_endpoint, env=env
        )
        try:
            with grpc.insecure_channel(perception.grpc_target) as channel:
                yield Stack(maptile, perception, channel, zenoh_endpoint)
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


def _with_cameras(frame: FrameRequest, cameras: list[CameraInput]) -> FrameRequest:
    return dataclasses.replace(frame, cameras=tuple(cameras))


def _declaring(width: int, height: int) -> bytes:
    """A few hundred bytes of JPEG whose frame header declares width x height (a decompression bomb)."""
    buffer = io.BytesIO()
    Image.new("RGB", (8, 8), (90, 120, 30)).save(buffer, format="JPEG")
    data = bytearray(buffer.getvalue())
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _large_jpeg(side: int) -> bytes:
    """A legal side x side JPEG (smooth, so the file stays small while decoding still costs)."""
    yy, xx = np.indices((side, side))
    rgb = np.stack([(xx // 8) % 256, (yy // 8) % 256, ((xx + yy) // 16) % 256], -1).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=80)
    return buffer.getvalue()


def _camera(base: CameraInput, jpeg: bytes, width: int, height: int) -> CameraInput:
    intrinsics = dataclasses.replace(base.intrinsics, width_px=width, height_px=height)
    return dataclasses.replace(base, jpeg=jpeg, intrinsics=intrinsics)


# ---------------------------------------------------------------- finding 11


def test_a_decompression_bomb_is_a_per_frame_error_and_the_stream_goes_on(stack: Stack) -> None:
    bomb = _declaring(20_000, 20_000)
    assert len(bomb) < 1000
    base = _frame(12)
    bombed = _with_cameras(base, [_camera(base.cameras[0], bomb, 20_000, 20_000), *base.cameras[1:]])
    with PerceptionClient(stack.perception.grpc_target) as client:
        results = list(client.stream([_frame(11), bombed, _frame(13)]))
        codes = [r.error_code for r in results]
        assert codes == ["", "INVALID_ARGUMENT", ""], [r.error_message for r in results]
        assert "too large" in results[1].error_message and "jpeg" in results[1].error_message
        with pytest.raises(InvalidArgument) as err:
            client.perceive(bombed)
        assert err.value.field.endswith(".jpeg")
    with httpx.Client(base_url=stack.perception.http_base, timeout=60) as http:
        reply = http.post("/v1/perceive", json=rest_body(bombed))
    assert reply.status_code == 400 and reply.json()["field"].endswith(".jpeg"), reply.text
    assert stack.serving()


# ---------------------------------------------------------------- finding 12


def test_decoding_a_large_frame_leaves_the_event_loop_free(stack: Stack) -> None:
    big = _large_jpeg(3072)
    base = _frame(20)
    # Six legal 3072 x 3072 images and a seventh cut short: decoding costs a while, then the frame fails
    # (so no model time blurs the measurement). The frame is sent until two seconds have passed, so a
    # fast machine still gives the health probes enough decodes to overlap.
    cameras = [_camera(c, big, 3072, 3072) for c in base.cameras[:6]]
    cameras.append(_camera(base.cameras[6], big[: len(big) // 2], 3072, 3072))
    frame = _with_cameras(base, cameras)
    frame_seconds: list[float] = []
    errors: list[object] = []

    def send() -> None:
        with PerceptionClient(stack.perception.grpc_target) as client:
            while len(frame_seconds) < 3 or sum(frame_seconds) < 2.0:
                start = time.monotonic()
                try:
                    client.perceive(frame, timeout_s=120)
                    errors.append("accepted")
                except InvalidArgument as exc:
                    errors.append(exc)
                frame_seconds.append(time.monotonic() - start)

    sender = threading.Thread(target=send)
    sender.start()
    latencies = []
    while sender.is_alive():
        start = time.monotonic()
        assert stack.serving(timeout_s=60)
        latencies.append(time.monotonic() - start)
        time.sleep(0.02)
    sender.join()
    assert errors and all(isinstance(e, InvalidArgument) for e in errors), errors
    assert len(latencies) >= 5, (frame_seconds, latencies)
    # Decoding on the loop holds nearly every health call for most of a decode (the next frame follows
    # at once); off the loop they take milliseconds. The median ignores a lone pause of a busy machine.
    assert float(np.median(latencies)) < 0.25 * min(frame_seconds), (frame_seconds, latencies)


def test_the_number_of_open_streams_is_bounded(stack: Stack) -> None:
    with PerceptionClient(stack.perception.grpc_target) as client:
        first, second = client.open_stream(), client.open_stream()
        assert not first.send(_frame(30, vehicle="s1")).error_code
        assert not second.send(_frame(30, vehicle="s2")).error_code
        with pytest.raises(ServiceUnavailable) as err:
            list(client.stream([_frame(30, vehicle="s3")], timeout_s=30))
        assert err.value.field == "RESOURCE_EXHAUSTED" and "streams" in err.value.message
        first.close()
        second.close()
        deadline = time.monotonic() + 20
        while True:  # the server counts a stream closed once it has seen the end
            try:
                results = list(client.stream([_frame(31, vehicle="s3")], timeout_s=30))
                break
            except ServiceUnavailable:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert not results[0].error_code


# ---------------------------------------------------------------- finding 13


def test_one_vehicle_s_absurd_pose_does_not_degrade_another(stack: Stack) -> None:
    far = dataclasses.replace(_frame(40, vehicle="far"), city_T_ego=SE3.from_yaw(0.0, np.array([3e10, 0, 0])))
    with PerceptionClient(stack.perception.grpc_target) as client:
        assert client.perceive(_frame(40, vehicle="near")).prior_status == "ok"
        with pytest.raises(InvalidArgument) as err:
            client.perceive(far, timeout_s=60)
        assert err.value.field == "city_T_ego.translation"
        stream = client.open_stream()
        bad = stream.send(far)
        good = stream.send(_frame(41, vehicle="far"))
        stream.close()
        near = client.perceive(_frame(42, vehicle="near"))
    assert bad.error_code == "INVALID_ARGUMENT" and not good.error_code
    assert near.prior_used and near.prior_status == "ok", near.prior_status


def test_a_refused_prior_query_is_not_an_outage(stack: Stack) -> None:
    from priormap.retrieval import PatchQuery
    from priormap_perception.serving.priors import PriorSource

    # A cache range over the service's limit: every query of this source is refused (INVALID_ARGUMENT).
    source = PriorSource(stack.maptile.grpc_target, range_m=480.0, margin_m=30.0, retry_s=30.0)
    try:
        query = PatchQuery("SYN", SE3.from_yaw(0.0, np.array([1.0, 1.0, 0.0])), 50.0, _frame(0).timestamp_ns)
        first = source.fetch("SYN", query, True)
        second = source.fetch("SYN", query, True)
    finally:
        source.close()
    assert first.status == second.status == "refused", (first.detail, second.detail)
    assert "range_m" in first.detail and source.available


# ---------------------------------------------------------------- finding 14


def _set(body: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(body)
    *parents, leaf = path.split(".")
    node: Any = out
    for part in parents:
        node = node[int(part)] if part.isdigit() else node[part]
    node[leaf] = value
    return out


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("cameras.0.intrinsics.width_px", 2**40),
        ("cameras.0.intrinsics.height_px", -1),
        ("timestamp_ns", 2**70),
        ("timestamp_ns", -5),
        ("vehicle_id", "\ud800"),
        ("cameras.0.name", "\udfff"),
        ("log_id", "x" * 10_000),
        ("score_threshold", 7.0),
        ("cameras.0.intrinsics.fx_px", float("nan")),
        ("city_T_ego.translation_m", [float("inf"), 0.0, 0.0]),
    ],
)
def test_rest_out_of_range_values_are_422_naming_the_field(stack: Stack, path: str, value: Any) -> None:
    body = _set(rest_body(_frame(50)), path, value)
    with httpx.Client(base_url=stack.perception.http_base, timeout=60) as http:
        reply = http.post("/v1/perceive", content=json.dumps(body), headers=JSON)
    assert reply.status_code == 422, reply.text
    located = [".".join(str(p) for p in e["loc"]) for e in reply.json()["detail"]]
    assert any(loc.startswith(f"body.{path}") for loc in located), located


def test_rest_bodies_over_the_message_limit_are_413(stack: Stack) -> None:
    body = rest_body(_frame(51))
    body["cameras"][0]["jpeg_base64"] = "A" * (MAX_MESSAGE_BYTES + 10)
    raw = json.dumps(body).encode()
    with httpx.Client(base_url=stack.perception.http_base, timeout=60) as http:
        declared = http.post("/v1/perceive", content=raw, headers=JSON)
        chunked = http.post(
            "/v1/perceive",
            content=(raw[i : i + 65536] for i in range(0, len(raw), 65536)),
            headers=JSON,
        )
        fine = http.post("/v1/perceive", json=rest_body(_frame(52)))
    assert declared.status_code == chunked.status_code == 413, (declared.text, chunked.text)
    for reply in (declared, chunked):  # the documented JSON error body, as every refusal has
        assert reply.headers["content-type"] == "application/json" and reply.json()["field"] == "request"
    assert fine.status_code == 200, fine.text


# ------------------------------------------------- Zenoh: tile events need the event key's signature


def _metric(stack: Stack, name: str) -> float:
    with httpx.Client(base_url=stack.perception.http_base, timeout=30) as http:
        text = http.get("/metrics").text
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(name))


def test_tile_events_without_the_event_signature_are_dropped(stack: Stack) -> None:
    accepted = 'priormap_perception_tile_events_total{outcome="accepted"}'
    rejected = 'priormap_perception_tile_events_total{outcome="rejected"}'
    before = _metric(stack, accepted), _metric(stack, rejected)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([stack.zenoh_endpoint]))
    key = keys.tile_event_key(TileKey("SYN", 0, 0))
    payload = json.dumps({"kind": "committed", "city": "SYN", "tx": 0, "ty": 0}).encode()
    with zenoh.open(conf) as session:
        time.sleep(1.0)  # let the peers connect
        session.put(key, payload)
        session.put(key, payload, attachment=event_signature(key, payload, "a guess"))
        deadline = time.monotonic() + 20
        while _metric(stack, rejected) < before[1] + 2 and time.monotonic() < deadline:
            time.sleep(0.2)
    assert _metric(stack, rejected) == before[1] + 2
    # The map-tile service's own events, signed with the shared key, are taken.
    with MapTileClient(stack.maptile.grpc_target) as client:
        meta, layers = synthetic_traversal(7, city="SYN", tiles=[TileKey("SYN", 0, 0)], points_per_tile=50)
        client.ingest_traversal(meta, layers)
    deadline = time.monotonic() + 20
    while _metric(stack, accepted) <= before[0] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _metric(stack, accepted) > before[0]
