"""The perception service as a process over real gRPC/REST, with a real map-tile process for priors:
unary and streaming inference, prior usage, bad input per frame, and degraded mode with recovery."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import torch

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap_client import MapTileClient
from priormap_client.perception import FrameRequest, PerceptionClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.services.perception.serving.frames import T0, _frame, rest_body
from tests.support.procs import free_port, start_maptile, stop_process, wait_grpc_healthy


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("perception")
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    maptile = start_maptile(root / "map.zarr", root)
    tiles = [TileKey("SYN", tx, ty) for tx in range(-2, 2) for ty in range(-2, 2)]
    with MapTileClient(maptile.grpc_target) as client:
        for i in range(2):
            meta, layers = synthetic_traversal(i, city="SYN", tiles=tiles, points_per_tile=500)
            client.ingest_traversal(meta, layers)
    grpc_port, http_port = free_port(), free_port()
    env = dict(os.environ, PRIORMAP_PERCEPTION_MAPTILE_RETRY_S="0.5", PRIORMAP_PERCEPTION_THREADS="1")
    log = open(root / "perception.log", "wb")  # noqa: SIM115  (the process outlives this block)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "priormap_apps.cli.main",
            "serve",
            "perception",
            "--checkpoint",
            str(checkpoint),
            "--maptile",
            maptile.grpc_target,
            "--grpc-port",
            str(grpc_port),
            "--http-port",
            str(http_port),
            "--zenoh-connect",
            maptile.zenoh_endpoint,
            "--max-batch",
            "4",
            "--batch-timeout-ms",
            "50",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        wait_grpc_healthy(f"127.0.0.1:{grpc_port}", timeout_s=120, proc=proc)
        yield {
            "target": f"127.0.0.1:{grpc_port}",
            "http": f"http://127.0.0.1:{http_port}",
            "maptile": maptile,
            "root": root,
        }
    finally:
        stop_process(proc)
        stop_process(maptile.proc)
        log.close()


def test_unary_inference_uses_the_prior(stack):
    with PerceptionClient(stack["target"]) as client:
        result = client.perceive(_frame(0))
    assert result.prior_used and result.prior_status == "ok"
    assert set(result.prior_traversals) == {"trav-0000", "trav-0001"} and result.prior_points > 0
    assert result.center_m.shape[1] == 3 and len(result.category) == len(result.score)
    assert result.polylines_m.shape[1:] == (20, 2)
    assert np.all(np.isfinite(result.center_m))
    with PerceptionClient(stack["target"]) as client:
        camera_only = client.perceive(_frame(0, use_prior=False))
    assert not camera_only.prior_used and camera_only.prior_status == "disabled"


def test_own_log_is_excluded_from_the_prior(stack):
    with PerceptionClient(stack["target"]) as client:
        result = client.perceive(_frame(0, log_id="log-0001"))
    assert result.prior_traversals == ("trav-0000",)


def test_stream_keeps_state_and_rejects_out_of_order_frames(stack):
    with PerceptionClient(stack["target"]) as client:
        frames = [_frame(1), _frame(2), _frame(3, ts=_frame(1).timestamp_ns), _frame(4)]
        results = list(client.stream(frames))
    assert [r.error_code for r in results] == ["", "", "INVALID_ARGUMENT", ""]
    assert "out of order" in results[2].error_message
    assert all(r.prior_used for i, r in enumerate(results) if i != 2)


def test_bad_frames_get_clear_errors_and_other_streams_are_unaffected(stack):
    good = _frame(5)
    wrong_count = _frame(5, cameras=good.cameras[:5])
    broken = (
        dataclasses.replace(good.cameras[0], jpeg=b"not a jpeg"),
        *good.cameras[1:],
    )
    mismatched = (
        dataclasses.replace(
            good.cameras[0], intrinsics=dataclasses.replace(good.cameras[0].intrinsics, width_px=128)
        ),
        *good.cameras[1:],
    )
    with PerceptionClient(stack["target"]) as client:
        for frame, needle in (
            (wrong_count, "cameras"),
            (_frame(5, cameras=broken), "jpeg"),
            (_frame(5, cameras=mismatched), "intrinsics"),
        ):
            with pytest.raises(InvalidArgument) as err:
                client.perceive(frame)
            assert needle in err.value.field
        stream_a = client.open_stream()
        stream_b = client.open_stream()
        assert not stream_a.send(_frame(6, vehicle="a")).error_code
        bad = stream_b.send(_frame(6, vehicle="b", cameras=broken))
        assert bad.error_code == "INVALID_ARGUMENT"
        assert not stream_a.send(_frame(7, vehicle="a")).error_code
        assert not stream_b.send(_frame(7, vehicle="b")).error_code
        stream_a.close()
        stream_b.close()
    pose = _frame(0).city_T_ego
    bad_pose = FrameRequest("v", "l", "SYN", T0, pose, good.cameras).to_proto()
    bad_pose.city_T_ego.rotation_row_major[0] = 2.0
    import grpc

    from priormap.v1 import perception_pb2_grpc

    with grpc.insecure_channel(stack["target"]) as channel:
        with pytest.raises(grpc.RpcError) as err:
            perception_pb2_grpc.PerceptionServiceStub(channel).Perceive(bad_pose, timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details().startswith("city_T_ego.rotation")


def test_rest_perceive_health_and_metrics(stack):
    frame = _frame(8)
    body = {**rest_body(frame), "vehicle_id": "rest", "log_id": "x", "city": "SYN"}
    with httpx.Client(base_url=stack["http"], timeout=60) as http:
        out = http.post("/v1/perceive", json=body)
        assert out.status_code == 200, out.text
        assert out.json()["prior"]["used"] is True
        body["cameras"] = body["cameras"][:3]
        bad = http.post("/v1/perceive", json=body)
        assert bad.status_code == 400 and bad.json()["field"] == "cameras"
        ready = http.get("/readyz").json()
        assert ready["model_loaded"] and ready["maptile_reachable"] and ready["mode"] == "prior"
        metrics = http.get("/metrics").text
        assert 'priormap_perception_prior_total{status="ok"}' in metrics
        assert "priormap_perception_seconds_bucket" in metrics


def test_degraded_mode_when_the_map_tile_service_is_down_and_recovery(stack):
    maptile = stack["maptile"]
    stop_process(maptile.proc)
    with PerceptionClient(stack["target"]) as client:
        # A pose beyond the cached tiles forces a fetch, which fails: answered camera-only.
        far = _frame(9)
        far = FrameRequest(
            far.vehicle_id,
            far.log_id,
            far.city,
            far.timestamp_ns,
            SE3.from_yaw(0.0, np.array([900.0, 900.0, 0.0])),
            far.cameras,
        )
        down = client.perceive(far)
        assert not down.prior_used and down.prior_status == "maptile_unavailable"
        assert down.center_m.shape[1] == 3  # still answered, camera-only
        with httpx.Client(base_url=stack["http"], timeout=30) as http:
            assert http.get("/readyz").json()["mode"] == "camera-only"
        # Restart the map-tile service on the same store and port: the next frames use the prior again.
        port = maptile.grpc_target.rsplit(":", 1)[1]
        restarted = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "priormap_apps.cli.main",
                "serve",
                "maptile",
                "--store",
                str(stack["root"] / "map.zarr"),
                "--grpc-port",
                port,
                "--http-port",
                str(free_port()),
                "--no-zenoh",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_grpc_healthy(maptile.grpc_target, proc=restarted)
            deadline = time.monotonic() + 20
            while True:
                again = client.perceive(_frame(10))
                if again.prior_used or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert again.prior_used and again.prior_status == "ok"
        finally:
            stop_process(restarted)
