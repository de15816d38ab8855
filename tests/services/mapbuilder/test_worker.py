"""Two real worker processes over one JetStream queue (a real nats-server), a real map-tile process, gRPC and
Zenoh on loopback: jobs run once, bad jobs fail with a reason, a commit announces its tiles and the patch
reads them, the NATS server and a worker are killed with SIGKILL mid-job and nothing is lost."""

from __future__ import annotations

import json
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
import zenoh

from priormap import keys
from priormap.geometry import SE3
from priormap.mapformat import TILE_SIZE_M
from priormap.processes import NatsServer
from priormap.retrieval import PatchQuery
from priormap.v1 import mapbuilder_pb2, mapbuilder_pb2_grpc
from priormap_client.maptile import MapTileClient
from tests.services.mapbuilder.conftest import CAMS
from tests.services.mapbuilder.workers import Worker, start_worker
from tests.support.nats import nats_server
from tests.support.procs import maptile_process, stop_process

BLOCK = zenoh.CongestionControl.BLOCK  # a submission is a command: never dropped under load

OPTIONS = mapbuilder_pb2.IngestOptions(reconstruction="oracle", cameras=list(CAMS), frames_per_chunk=3)
FINAL = (
    mapbuilder_pb2.JOB_STATE_SUCCEEDED,
    mapbuilder_pb2.JOB_STATE_FAILED,
    mapbuilder_pb2.JOB_STATE_CANCELLED,
)


@dataclass
class Cluster:
    maptile_target: str
    workers: list[Worker]
    stubs: list[mapbuilder_pb2_grpc.MapBuilderServiceStub]
    nats: NatsServer
    events: list[dict] = field(default_factory=list)  # type: ignore[type-arg]
    tile_events: list[dict] = field(default_factory=list)  # type: ignore[type-arg]
    lock: threading.Lock = field(default_factory=threading.Lock)
    session: Any = None

    def wait(self, job_id: str, timeout_s: float = 60.0) -> mapbuilder_pb2.Job:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.stubs[0].GetJob(mapbuilder_pb2.GetJobRequest(job_id=job_id), timeout=5)
            if job.state in FINAL:
                return job
            time.sleep(0.2)
        raise TimeoutError(
            f"job {job_id} not final; logs:\n" + "\n".join(w.log.read_text() for w in self.workers)
        )

    def kinds(self, job_id: str) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events if e.get("job_id") == job_id]


@pytest.fixture(scope="module")
def world_copy(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One private world for this module's cluster (the tests damage it, in order)."""
    dst = tmp_path_factory.mktemp("workerworld") / "w"
    shutil.copytree(world, dst)
    return dst


@pytest.fixture(scope="module")
def cluster(world_copy: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    # One NATS server, one map-tile process and two workers for the module (starting them costs ~13 s);
    # the tests run in file order and the last one kills a worker.
    tmp_path = tmp_path_factory.mktemp("cluster")
    with (
        nats_server(tmp_path) as nats,
        maptile_process(tmp_path / "map.zarr", tmp_path / "logs") as mp,
    ):
        w1 = start_worker("w1", nats.url, [world_copy], mp.grpc_target, tmp_path, lease_s=3.0)
        workers = [w1]
        try:
            workers.append(
                start_worker(
                    "w2",
                    nats.url,
                    [world_copy],
                    mp.grpc_target,
                    tmp_path,
                    connect=w1.zenoh_endpoint,
                    lease_s=3.0,
                )
            )
            conf = zenoh.Config()
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            endpoints = [w.zenoh_endpoint for w in workers] + [mp.zenoh_endpoint]
            conf.insert_json5("connect/endpoints", json.dumps(endpoints))
            channels = [grpc.insecure_channel(w.target) for w in workers]
            c = Cluster(
                mp.grpc_target,
                workers,
                [mapbuilder_pb2_grpc.MapBuilderServiceStub(ch) for ch in channels],
                nats,
            )

            def on_event(sample: zenoh.Sample) -> None:
                with c.lock:
                    c.events.append(json.loads(sample.payload.to_bytes()))

            def on_tile(sample: zenoh.Sample) -> None:
                with c.lock:
                    c.tile_events.append(json.loads(sample.payload.to_bytes()))

            with zenoh.open(conf) as session:
                subs = [
                    session.declare_subscriber(f"{keys.JOB_EVENTS}/**", on_event),
                    session.declare_subscriber(keys.TILE_EVENTS_ALL, on_tile),
                ]
                c.session = session
                time.sleep(1.0)  # let the peers connect
                yield c
                for sub in subs:
                    sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub leaves it untyped
            for ch in channels:
                ch.close()
        finally:
            for w in workers:
                stop_process(w.proc)


def _logs(world: Path) -> list[Path]:
    return sorted((world / "train").iterdir())


def test_jobs_by_grpc_and_zenoh_run_once_and_reingest_replaces(cluster: Cluster, world_copy: Path) -> None:
    log0, log1 = _logs(world_copy)
    a = cluster.stubs[0].SubmitTraversal(
        mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log0), options=OPTIONS)
    )
    again = cluster.stubs[1].SubmitTraversal(
        mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log0), options=OPTIONS)
    )
    assert again.job_id == a.job_id  # same drive and options while active: one job
    cluster.session.put(
        keys.JOB_SUBMIT,
        json.dumps(
            {
                "log_dir": str(log1),
                "request_id": "r1",
                "options": {"reconstruction": "oracle", "cameras": list(CAMS), "frames_per_chunk": 3},
            }
        ),
        congestion_control=BLOCK,
    )
    deadline = time.monotonic() + 20
    b_id = ""
    while not b_id and time.monotonic() < deadline:
        with cluster.lock:
            b_id = next((e["job_id"] for e in cluster.events if e.get("request_id") == "r1"), "")
        time.sleep(0.1)
    assert b_id, "Zenoh submission was not accepted"
    job_a, job_b = cluster.wait(a.job_id), cluster.wait(b_id)
    assert job_a.state == job_b.state == mapbuilder_pb2.JOB_STATE_SUCCEEDED, (
        job_a.error_message,
        job_b.error_message,
    )
    assert job_a.traversal_id == log0.name and job_a.counts.voxels_out > 0 and job_a.chunks_done == 2
    counts = job_a.counts
    assert counts.points_in >= counts.kept_confidence >= counts.kept_consistent >= counts.kept_dynamic > 0
    assert json.loads(job_a.result_json)["oracle"] is True
    time.sleep(0.5)
    for job in (job_a, job_b):
        kinds = cluster.kinds(job.job_id)
        assert kinds.count("started") == 1 and kinds.count("succeeded") == 1, [
            e for e in cluster.events if e.get("job_id") == job.job_id and e["kind"] != "progress"
        ]
        assert "progress" in kinds
    with MapTileClient(cluster.maptile_target) as client:
        first = {t.meta.traversal_id: t.version for t in client.list_traversals()}
        assert set(first) == {log0.name, log1.name}
        # Re-ingesting a finished drive replaces its layers; the map still holds each drive once.
        c = cluster.stubs[1].SubmitTraversal(
            mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log0), options=OPTIONS)
        )
        assert c.job_id != a.job_id
        assert cluster.wait(c.job_id).state == mapbuilder_pb2.JOB_STATE_SUCCEEDED
        second = {t.meta.traversal_id: t.version for t in client.list_traversals()}
        assert set(second) == set(first) and second[log0.name] != first[log0.name]
    listed = cluster.stubs[0].ListJobs(
        mapbuilder_pb2.ListJobsRequest(state=mapbuilder_pb2.JOB_STATE_SUCCEEDED)
    )
    assert {j.job_id for j in listed.jobs} == {a.job_id, b_id, c.job_id}


def test_bad_jobs_fail_with_a_reason_and_write_nothing(
    cluster: Cluster, world_copy: Path, tmp_path: Path
) -> None:
    with MapTileClient(cluster.maptile_target) as client:
        before = {t.meta.traversal_id: t.version for t in client.list_traversals()}
    outside = tmp_path / "elsewhere" / "train" / "x"
    shutil.copytree(_logs(world_copy)[0], outside)
    with pytest.raises(grpc.RpcError) as err:
        cluster.stubs[0].SubmitTraversal(
            mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(outside), options=OPTIONS)
        )
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "log_dir" in (err.value.details() or "")
    with pytest.raises(grpc.RpcError) as err:
        cluster.stubs[0].SubmitTraversal(
            mapbuilder_pb2.SubmitTraversalRequest(
                log_dir=str(_logs(world_copy)[0]),
                options=mapbuilder_pb2.IngestOptions(reconstruction="colmap"),
            )
        )
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "backend" in (err.value.details() or "")
    with pytest.raises(grpc.RpcError) as err:
        cluster.stubs[0].GetJob(mapbuilder_pb2.GetJobRequest(job_id="f" * 32))
    assert err.value.code() == grpc.StatusCode.NOT_FOUND

    log1 = _logs(world_copy)[1]
    image = sorted((log1 / "sensors" / "cameras" / CAMS[1]).iterdir())[5]  # the last chunk: found late
    image.write_bytes(b"corrupt")
    job = cluster.stubs[0].SubmitTraversal(
        mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log1), options=OPTIONS)
    )
    done = cluster.wait(job.job_id)
    assert done.state == mapbuilder_pb2.JOB_STATE_FAILED and image.name in done.error_field, done
    with MapTileClient(cluster.maptile_target) as client:
        assert {t.meta.traversal_id: t.version for t in client.list_traversals()} == before

    bad = {"log_dir": str(outside), "request_id": "bad"}
    cluster.session.put(keys.JOB_SUBMIT, json.dumps(bad), congestion_control=BLOCK)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with cluster.lock:
            rejected = [
                e for e in cluster.events if e.get("kind") == "rejected" and e.get("request_id") == "bad"
            ]
        if rejected:
            break
        time.sleep(0.1)
    assert rejected and rejected[0]["error"]["field"] == "log_dir"


def test_a_commit_announces_its_tiles_and_the_patch_reads_them(cluster: Cluster, world_copy: Path) -> None:
    log1 = _logs(world_copy)[0]  # the other drive has a corrupt image now
    options = mapbuilder_pb2.IngestOptions(
        reconstruction="oracle", cameras=[CAMS[0], CAMS[2]], frames_per_chunk=3
    )
    with cluster.lock:
        before = len(cluster.tile_events)
    job = cluster.stubs[0].SubmitTraversal(
        mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log1), options=options)
    )
    done = cluster.wait(job.job_id)
    assert done.state == mapbuilder_pb2.JOB_STATE_SUCCEEDED, done.error_message
    version = json.loads(done.result_json)["commit"]["version"]
    deadline = time.monotonic() + 20
    announced: list[dict[str, Any]] = []
    while not announced and time.monotonic() < deadline:
        with cluster.lock:
            new = cluster.tile_events[before:]
            announced = [e for e in new if e.get("traversal_id") == log1.name and e.get("version")]
        time.sleep(0.1)
    assert announced, "no tile-updated event for the commit"
    assert {e["kind"] for e in announced} == {"commit"}
    tile = announced[0]
    center = np.array([(tile["tx"] + 0.5) * TILE_SIZE_M, (tile["ty"] + 0.5) * TILE_SIZE_M, 0.0])
    query = PatchQuery(city=tile["city"], city_T_ego=SE3.from_yaw(0.0, center), range_m=TILE_SIZE_M / 2)
    with MapTileClient(cluster.maptile_target) as client:
        patch = client.get_patch(query)
        assert {t.meta.traversal_id: t.version for t in client.list_traversals()}[log1.name] == version
    assert patch.point_count > 0
    assert log1.name in {pl.layer.traversal_id for pl in patch.layers}


def test_a_nats_server_killed_mid_job_loses_nothing(cluster: Cluster, world_copy: Path) -> None:
    log0 = _logs(world_copy)[0]  # the other drive has a corrupt image now
    jobs = [
        cluster.stubs[0].SubmitTraversal(
            mapbuilder_pb2.SubmitTraversalRequest(
                log_dir=str(log0),
                options=mapbuilder_pb2.IngestOptions(
                    reconstruction="oracle", cameras=[cam], frames_per_chunk=chunk
                ),
            )
        )
        for cam in CAMS
        for chunk in (2, 3)
    ]
    cluster.nats.kill()  # accepted submissions are queued or running when the server dies
    time.sleep(1.0)
    with pytest.raises(grpc.RpcError) as err:  # meanwhile a submission gets a clear error
        cluster.stubs[0].SubmitTraversal(
            mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log0), options=OPTIONS), timeout=30
        )
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "nats_url" in (err.value.details() or "")
    cluster.nats.restart()
    cluster.nats.wait_ready()
    done = [cluster.wait(j.job_id, timeout_s=120) for j in jobs]
    assert all(d.state == mapbuilder_pb2.JOB_STATE_SUCCEEDED for d in done), [d.error_message for d in done]
    assert len({d.job_id for d in done}) == len(jobs)


def test_a_killed_worker_s_job_is_retried_by_the_other(cluster: Cluster, world_copy: Path) -> None:
    slow = mapbuilder_pb2.IngestOptions(reconstruction="planesweep", cameras=list(CAMS), frames_per_chunk=3)
    log0 = _logs(world_copy)[0]
    with MapTileClient(cluster.maptile_target) as client:
        before = {t.meta.traversal_id: t.version for t in client.list_traversals()}
    job = cluster.stubs[0].SubmitTraversal(
        mapbuilder_pb2.SubmitTraversalRequest(log_dir=str(log0), options=slow)
    )
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        current = cluster.stubs[0].GetJob(mapbuilder_pb2.GetJobRequest(job_id=job.job_id))
        if current.state == mapbuilder_pb2.JOB_STATE_RUNNING and current.worker_id:
            break
        time.sleep(0.05)
    victim = next(
        w for w, name in zip(cluster.workers, ("w1", "w2"), strict=True) if name == current.worker_id
    )
    victim.proc.kill()
    victim.proc.wait(timeout=10)
    survivor = 1 if victim is cluster.workers[0] else 0
    cluster.stubs[0] = cluster.stubs[survivor]
    done = cluster.wait(job.job_id, timeout_s=90)
    assert done.state == mapbuilder_pb2.JOB_STATE_SUCCEEDED, done.error_message
    assert done.attempts == 2 and done.worker_id != current.worker_id
    with MapTileClient(cluster.maptile_target) as client:
        after = {t.meta.traversal_id: t for t in client.list_traversals()}
        assert set(after) == set(before) and after[log0.name].version != before[log0.name]
        assert after[log0.name].meta.reconstruction_backend == "planesweep"
