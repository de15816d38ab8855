"""The whole loop with all three services as processes on loopback: ingest -> patch -> inference, a new
drive arriving while a vehicle is being served, and the map-tile service restarting under load."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time

import pytest
import torch

from priormap.processes import NatsServer, ServiceProcess, free_port
from priormap.retrieval import PatchQuery
from priormap_apps.replay import frames_of_log
from priormap_client import MapTileClient
from priormap_client.jobs import MapBuilderClient, state_name
from priormap_client.perception import FrameRequest, PerceptionClient
from tests.support.nats import nats_server


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "priormap_apps.cli.main",
            "world",
            "generate",
            "--out",
            str(root / "w"),
            "--seed",
            "11",
            "--num-logs",
            "1",
            "--frames",
            "12",
            "--width",
            "96",
            "--height",
            "64",
            "--num-val-logs",
            "0",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    train = root / "w" / "train"
    first = next(train.iterdir())
    # A second drive of the same streets: the same recording under another log id.
    shutil.copytree(first, train / f"{first.name[:-4]}beef")
    return root


@pytest.fixture(scope="module")
def stack(world):
    with nats_server(world) as nats:
        yield from _stack(world, nats)


def _stack(world, nats: NatsServer):
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    checkpoint = save_checkpoint(world / "tiny.pt", PerceptionModel(preset("tiny")))
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    ports = {name: free_port() for name in ("maptile", "builder", "perception")}
    targets = {name: f"127.0.0.1:{port}" for name, port in ports.items()}
    maptile_args = [
        "serve",
        "maptile",
        "--store",
        str(world / "map.zarr"),
        "--grpc-port",
        str(ports["maptile"]),
        "--http-port",
        str(free_port()),
        "--zenoh-listen",
        zenoh,
    ]
    services = {
        "maptile": ServiceProcess("maptile", maptile_args, world / "logs" / "maptile.log"),
        "builder": ServiceProcess(
            "builder",
            [
                "serve",
                "mapbuilder",
                "--nats-url",
                nats.url,
                "--data-root",
                str(world / "w"),
                "--pca-dir",
                str(world / "pca"),
                "--maptile",
                targets["maptile"],
                "--grpc-port",
                str(ports["builder"]),
                "--zenoh-connect",
                zenoh,
                "--backend",
                "oracle",
                "--features",
                "oracle-semantic",
            ],
            world / "logs" / "builder.log",
        ),
    }
    services["maptile"].wait_healthy(targets["maptile"])
    services["builder"].wait_healthy(targets["builder"])
    services["perception"] = ServiceProcess(
        "perception",
        [
            "serve",
            "perception",
            "--checkpoint",
            str(checkpoint),
            "--maptile",
            targets["maptile"],
            "--grpc-port",
            str(ports["perception"]),
            "--http-port",
            str(free_port()),
            "--zenoh-connect",
            zenoh,
        ],
        world / "logs" / "perception.log",
        env={"PRIORMAP_PERCEPTION_MAPTILE_RETRY_S": "0.5"},
    )
    services["perception"].wait_healthy(targets["perception"])
    state = {"services": services, "targets": targets, "maptile_args": maptile_args, "world": world}
    try:
        yield state
    finally:
        for service in reversed(list(state["services"].values())):
            service.stop()


def _ingest(stack, log_dir):
    with MapBuilderClient(stack["targets"]["builder"]) as builder:
        job = builder.submit(str(log_dir), reconstruction="oracle", features="oracle-semantic")
        (done,) = builder.wait([job.job_id], timeout_s=180)
    assert state_name(done.state) == "succeeded", done.error_message
    return done


def _live(frame: FrameRequest, vehicle: str = "live") -> FrameRequest:
    # The vehicle is on a new drive of its own ("live-drive"), so no recorded drive is excluded as its own.
    return FrameRequest(
        vehicle, "live-drive", frame.city, frame.timestamp_ns + 10**15, frame.city_T_ego, frame.cameras
    )


def test_ingest_patch_inference_new_drive_and_restart_under_load(stack):
    world = stack["world"]
    logs = sorted((world / "w" / "train").iterdir())
    original, revisit = (
        (p for p in logs if not p.name.endswith("beef")),
        (p for p in logs if p.name.endswith("beef")),
    )
    original, revisit = next(original), next(revisit)
    frames = [_live(f) for f in frames_of_log(world / "w", "train", original.name, interval=1)]

    # 1. ingest -> patch -> inference
    job = _ingest(stack, original)
    assert job.counts.voxels_out > 0 and job.traversal_id == original.name
    with MapTileClient(stack["targets"]["maptile"]) as maptile:
        patch = maptile.get_patch(PatchQuery(city="SYN", city_T_ego=frames[0].city_T_ego, range_m=40.0))
    assert patch.point_count > 0 and {pl.layer.traversal_id for pl in patch.layers} == {original.name}
    with PerceptionClient(stack["targets"]["perception"]) as perception:
        first = perception.perceive(frames[0])
    assert first.prior_used and first.prior_traversals == (original.name,)

    # 2. a new drive arrives while the vehicle is being served: its next patches include it
    results = []
    errors = []
    stop = threading.Event()

    def vehicle():
        try:
            drive()
        except Exception as exc:  # reported by the assertions below
            errors.append((time.monotonic(), exc))

    def drive():
        with PerceptionClient(stack["targets"]["perception"]) as client, client.open_stream() as stream:
            i = 0
            while not stop.is_set():
                frame = frames[i % len(frames)]
                sent = FrameRequest(
                    "live",
                    frame.log_id,
                    frame.city,
                    frame.timestamp_ns + (i // len(frames)) * 10**10,
                    frame.city_T_ego,
                    frame.cameras,
                )
                result = stream.send(sent)
                (errors if result.error_code else results).append((time.monotonic(), result))
                i += 1
                time.sleep(0.05)

    thread = threading.Thread(target=vehicle)
    thread.start()
    try:
        time.sleep(1.0)
        _ingest(stack, revisit)
        committed = time.monotonic()
        deadline = committed + 20
        while time.monotonic() < deadline:
            recent = [r for t, r in results if t > committed]
            if any(set(r.prior_traversals) == {original.name, revisit.name} for r in recent):
                break
            time.sleep(0.2)
        recent = [r for t, r in results if t > committed]
        assert any(set(r.prior_traversals) == {original.name, revisit.name} for r in recent), (
            f"frames after the commit never used the new drive: {len(results)} results, "
            f"{len(recent)} after it, "
            f"errors {errors[:1]}, last {[(r.prior_status, r.prior_traversals) for _, r in results[-2:]]}"
        )

        # 3. the map-tile service restarts under load: camera-only meanwhile, prior again after, no errors
        services = stack["services"]
        services["maptile"].stop()
        down_at = time.monotonic()
        time.sleep(1.5)
        services["maptile"] = ServiceProcess(
            "maptile", stack["maptile_args"], world / "logs" / "maptile-2.log"
        )
        services["maptile"].wait_healthy(stack["targets"]["maptile"])
        back_at = time.monotonic()
        deadline = back_at + 20
        while time.monotonic() < deadline and not any(r.prior_used for t, r in results if t > back_at + 0.5):
            time.sleep(0.2)
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not errors, errors[:1]
    assert all(r.prior_status in ("ok", "maptile_unavailable") for _, r in results)
    assert any(r.prior_used for t, r in results if t > back_at + 0.5), "the prior never came back"
    during = [r for t, r in results if down_at + 0.5 < t < back_at]
    assert all(
        r.center_m.shape[1:] == (3,) for r in during
    )  # answered meanwhile (camera-only or cached tiles)
