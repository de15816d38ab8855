"""The JetStream job queue against a real nats-server: one delivery at a time, leases, redelivery, attempts,
duplicate submissions, cancellation, release, and a server killed with SIGKILL."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap.processes import NatsServer
from priormap_mapbuilder.jobs import Claim, LeaseLost, QueueConfig, QueueUnavailable
from priormap_mapbuilder.nats_queue import JobQueue

pytestmark = pytest.mark.timeout(120)


def _config(server: NatsServer, **changes: Any) -> QueueConfig:
    return replace(QueueConfig(servers=(server.url,), connect_timeout_s=10.0, op_timeout_s=5.0), **changes)


@pytest.fixture
def queues(nats: NatsServer) -> Iterator[Any]:
    """`make(**config)`: a connected queue (a separate connection, as in another process), closed after."""
    with ExitStack() as stack:

        def make(**changes: Any) -> JobQueue:
            return stack.enter_context(JobQueue(_config(nats, **changes)))

        yield make


def _claim(queue: JobQueue, worker: str, timeout_s: float = 3.0) -> Claim:
    claim = queue.claim(worker, timeout_s)
    assert claim is not None, "no job was delivered"
    return claim


def test_workers_take_every_job_exactly_once_and_never_one_job_twice_at_once(queues: Any) -> None:
    submitter = queues()
    ids = {submitter.submit(f"/data/log{i}", {"features": "none"})[0].job_id for i in range(24)}
    running: set[str] = set()
    done: list[str] = []
    overlaps: list[str] = []
    lock = threading.Lock()

    def worker(name: str, queue: JobQueue) -> None:
        while (claim := queue.claim(name, 1.0)) is not None:
            job_id = claim.record.job_id
            with lock:
                if job_id in running:
                    overlaps.append(job_id)
                running.add(job_id)
            time.sleep(0.01)
            with lock:
                running.discard(job_id)
                done.append(job_id)
            queue.finish(claim, "succeeded")

    workers = [threading.Thread(target=worker, args=(f"w{i}", queues())) for i in range(4)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    assert not overlaps and sorted(done) == sorted(ids)
    records = submitter.list_jobs()
    assert {r.job_id for r in records} == ids
    assert all(r.state == "succeeded" and r.attempts == 1 and r.stream_seq > 0 for r in records)
    assert submitter.backlog() == (0, 0)  # every message acknowledged and gone


def test_duplicate_submissions_make_one_job_within_and_beyond_the_window(queues: Any) -> None:
    results: list[tuple[str, bool]] = []
    lock = threading.Lock()
    submitters = [queues(duplicate_window_s=1.0) for _ in range(6)]

    def submit(queue: JobQueue) -> None:
        record, created = queue.submit("/data/log", {"a": 1})
        with lock:
            results.append((record.job_id, created))

    threads = [threading.Thread(target=submit, args=(q,)) for q in submitters]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len({job_id for job_id, _ in results}) == 1 and sum(created for _, created in results) == 1
    queue = submitters[0]
    time.sleep(1.5)  # past the stream's de-duplication window: the KV key still makes it one job
    again, created = queue.submit("/data/log", {"a": 1})
    assert not created and again.job_id == results[0][0]
    other, created = queue.submit("/data/log", {"a": 2})
    assert created and other.job_id != again.job_id
    assert queue.backlog()[0] == 2  # one message per job
    claim = _claim(queue, "w")
    queue.finish(claim, "succeeded")
    rebuild, created = queue.submit(
        "/data/log", {"a": 1} if claim.record.job_id == again.job_id else {"a": 2}
    )
    assert created and rebuild.job_id != claim.record.job_id  # finished: a new job (a rebuild)


def test_an_expired_lease_is_redelivered_and_the_old_holder_is_fenced_off(queues: Any) -> None:
    queue = queues(lease_timeout_s=1.0)
    job = queue.submit("/data/log", {})[0]
    first = _claim(queue, "w1")
    assert queue.claim("w2", 0.5) is None  # leased to w1
    time.sleep(1.2)  # w1 sends no heartbeat: its lease expires
    other = queues(lease_timeout_s=1.0)  # another worker's connection
    second = _claim(other, "w2")
    assert second.record.job_id == job.job_id and second.record.attempts == 2
    assert second.previous_worker == "w1"
    with pytest.raises(LeaseLost):
        queue.update(first, chunks_done=1, chunks_total=2)
    with pytest.raises(LeaseLost):
        queue.finish(first, "succeeded")
    other.update(second, chunks_done=1, chunks_total=2)
    running = queue.get(job.job_id)
    assert (running.state, running.worker_id, running.chunks_done, running.chunks_total) == (
        "running",
        "w2",
        1,
        2,
    )
    other.finish(second, "succeeded")
    assert queue.get(job.job_id).state == "succeeded" and queue.backlog() == (0, 0)


def test_heartbeats_keep_the_lease(queues: Any) -> None:
    queue = queues(lease_timeout_s=1.0)
    queue.submit("/data/log", {})
    claim = _claim(queue, "w1")
    other = queues(lease_timeout_s=1.0)
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline:
        queue.heartbeat(claim)
        assert other.claim("w2", 0.3) is None
    queue.finish(claim, "succeeded")


def test_attempts_are_bounded_by_max_deliver(queues: Any) -> None:
    queue = queues(lease_timeout_s=0.5, max_attempts=2)
    job = queue.submit("/data/poison", {})[0]
    attempts = []
    for worker in ("w1", "w2", "w3"):  # two runs whose workers die, then the delivery that records it
        attempts.append(_claim(queue, worker).record.attempts)
        time.sleep(0.6)
    assert attempts == [1, 2, 3]
    assert queue.claim("w4", 1.5) is None  # max_deliver = max_attempts + 1: never a fourth delivery
    assert queue.get(job.job_id).state == "running"  # the service records it as failed (test_worker_loop)


def test_release_requeues_without_counting_and_cancel(queues: Any) -> None:
    queue = queues()
    job = queue.submit("/data/a", {})[0]
    claim = _claim(queue, "w1")
    queued = queue.release(claim)
    assert queued.state == "pending" and queued.attempts == 0 and queue.get(job.job_id).state == "pending"
    again = _claim(queue, "w2")
    assert again.record.attempts == 1 and again.record.stream_seq == queued.stream_seq
    assert queue.cancel(job.job_id).state == "running" and queue.cancel_requested(job.job_id)
    queue.finish(again, "cancelled")
    assert not queue.cancel_requested(job.job_id)
    with pytest.raises(FailedPrecondition):
        queue.cancel(job.job_id)
    pending = queue.submit("/data/b", {})[0]
    assert queue.cancel(pending.job_id).state == "cancelled"
    assert queue.claim("w1", 0.5) is None and queue.backlog() == (0, 0)  # its message went with it
    assert queue.submit("/data/b", {})[1]  # cancelled: a new submission makes a new job
    with pytest.raises(InvalidArgument):
        queue.get("../../etc")
    with pytest.raises(NotFound):
        queue.get("0" * 32)


def test_a_nats_server_killed_with_sigkill_loses_no_accepted_submission(
    nats: NatsServer, queues: Any
) -> None:
    queue = queues(lease_timeout_s=1.0, op_timeout_s=2.0)
    ids = {queue.submit(f"/data/log{i}", {})[0].job_id for i in range(5)}
    in_flight = _claim(queue, "w1")  # delivered, not acknowledged, when the server dies
    nats.kill()
    with pytest.raises(QueueUnavailable) as err:
        queue.submit("/data/during", {})
    assert err.value.field == "nats_url"
    nats.restart()
    nats.wait_ready()
    time.sleep(1.2)  # the in-flight job's lease runs out meanwhile
    seen: dict[str, int] = {}
    deadline = time.monotonic() + 30
    while len(seen) < len(ids) and time.monotonic() < deadline:
        try:
            claim = queue.claim("w2", 1.0)
        except QueueUnavailable:  # the client is still reconnecting
            time.sleep(0.2)
            continue
        if claim is not None:
            seen[claim.record.job_id] = claim.record.attempts
            queue.finish(claim, "succeeded")
    assert set(seen) == ids
    assert seen[in_flight.record.job_id] == 2  # redelivered after the restart
    assert all(r.state == "succeeded" for r in queue.list_jobs())
    assert queue.submit("/data/after", {})[1]


def test_an_unreachable_server_is_a_clear_error(tmp_path: Path) -> None:
    from tests.support.procs import free_port

    config = QueueConfig(servers=(f"nats://127.0.0.1:{free_port()}",), connect_timeout_s=1.0)
    with pytest.raises(QueueUnavailable) as err:
        JobQueue(config).connect()
    assert err.value.field == "nats_url" and "cannot reach" in err.value.message


def test_a_token_and_tls_protect_the_queue(tmp_path: Path) -> None:
    from tests.support.tls import make_tls

    tls = make_tls(tmp_path / "certs")
    extra = (
        'authorization { token: "queue-secret" }\n'
        f'tls {{ cert_file: "{tls.cert}", key_file: "{tls.key}" }}\n'
    )
    server = NatsServer(tmp_path / "nats", tmp_path / "nats.log", extra_config=extra)
    try:
        server.wait_ready()
        secure = QueueConfig(
            servers=(f"tls://127.0.0.1:{server.port}",),
            token="queue-secret",
            tls_ca_file=str(tls.ca),
            connect_timeout_s=5.0,
        )
        with JobQueue(secure) as queue:
            assert queue.submit("/data/log", {})[1]
        for refused in (replace(secure, token=""), replace(secure, tls_ca_file="")):  # no token; unknown CA
            with pytest.raises(QueueUnavailable):
                JobQueue(replace(refused, connect_timeout_s=2.0)).connect()
    finally:
        server.stop()
