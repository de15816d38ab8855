"""The durable job directory: atomic claims, leases, recovery, release and cancellation."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap_mapbuilder.jobs import JobStore


def test_concurrent_claims_take_every_job_exactly_once(tmp_path: Path) -> None:
    store = JobStore(tmp_path)
    ids = {store.submit(f"/data/log{i}", {"features": "none"})[0].job_id for i in range(40)}
    claimed: list[str] = []
    lock = threading.Lock()

    def worker(name: str) -> None:
        local = JobStore(tmp_path)  # a separate store object, as in another process
        while (record := local.claim(name)) is not None:
            with lock:
                claimed.append(record.job_id)

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(claimed) == sorted(ids)
    assert all(store.get(i).state == "running" and store.get(i).attempts == 1 for i in ids)


def test_submit_reuses_an_active_job_for_the_same_drive(tmp_path: Path) -> None:
    store = JobStore(tmp_path)
    a, created_a = store.submit("/data/log", {"x": 1})
    b, created_b = store.submit("/data/log", {"x": 1})
    c, created_c = store.submit("/data/log", {"x": 2})
    assert created_a and not created_b and created_c and a.job_id == b.job_id != c.job_id


def test_expired_lease_is_requeued_then_failed_after_max_attempts(tmp_path: Path) -> None:
    store = JobStore(tmp_path, lease_timeout_s=0.2, max_attempts=2)
    job = store.submit("/data/log", {})[0]
    store.claim("w1")
    assert store.recover_expired() == []  # lease fresh
    time.sleep(0.3)
    assert store.recover_expired() == [job.job_id]
    assert store.get(job.job_id).state == "pending"
    again = store.claim("w2")
    assert again is not None and again.attempts == 2
    store.heartbeat(job.job_id, "w2", 3, 5)
    running = store.get(job.job_id)
    assert (running.worker_id, running.chunks_done, running.chunks_total) == ("w2", 3, 5)
    time.sleep(0.3)
    store.recover_expired()
    failed = store.get(job.job_id)
    assert failed.state == "failed" and failed.error_field == "worker"


def test_release_and_cancel(tmp_path: Path) -> None:
    store = JobStore(tmp_path)
    job = store.submit("/data/a", {})[0]
    record = store.claim("w1")
    assert record is not None
    store.release(record)
    assert store.get(job.job_id).state == "pending" and store.get(job.job_id).attempts == 0
    assert store.cancel(job.job_id).state == "cancelled"
    with pytest.raises(FailedPrecondition):
        store.cancel(job.job_id)
    other = store.submit("/data/b", {})[0]
    store.claim("w1")
    store.cancel(other.job_id)
    assert store.cancel_requested(other.job_id)
    with pytest.raises(InvalidArgument):
        store.get("../../etc")
    with pytest.raises(NotFound):
        store.get("0" * 32)


def test_concurrent_submissions_of_one_drive_make_one_job(tmp_path: Path) -> None:
    results: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def submit() -> None:
        record, created = JobStore(tmp_path).submit("/data/log", {"a": 1})
        with lock:
            results.append((record.job_id, created))

    threads = [threading.Thread(target=submit) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len({job_id for job_id, _ in results}) == 1 and sum(created for _, created in results) == 1
    store = JobStore(tmp_path)
    record = store.claim("w")
    assert record is not None
    store.finish(record, "succeeded")
    fresh, created = store.submit("/data/log", {"a": 1})  # finished: a new job (a rebuild)
    assert created and fresh.job_id != record.job_id


def test_unreachable_maptile_is_retried_then_failed(tmp_path: Path, log_dirs: list[Path]) -> None:
    from priormap_mapbuilder.settings import load_settings
    from priormap_mapbuilder.worker import MapBuilderService
    from tests.support.procs import free_port

    settings = load_settings(
        jobs_dir=str(tmp_path / "jobs"),
        data_roots=[str(log_dirs[0].parent.parent)],
        pca_dir=str(tmp_path / "pca"),
        maptile_target=f"127.0.0.1:{free_port()}",
        default_reconstruction="oracle",
        max_attempts=2,
        zenoh_enabled=False,
    )
    service = MapBuilderService(settings)
    service.writer.timeout_s = 2.0
    events: list[str] = []
    service.add_listener(lambda kind, record, extra: events.append(kind))
    job = service.submit(
        str(log_dirs[0]), {"cameras": ["ring_front_left"], "frames_per_chunk": 3, "max_frames": 3}
    )
    first = service.store.claim("w")
    assert first is not None
    assert service.run_job(first).state == "pending" and events[-1] == "retrying"
    second = service.store.claim("w")
    assert second is not None and second.attempts == 2
    final = service.run_job(second)
    assert final.state == "failed" and final.error_field == "UNAVAILABLE" and job.job_id == final.job_id


def _service(tmp_path: Path, log_dirs: list[Path]):  # type: ignore[no-untyped-def]
    from priormap_mapbuilder.settings import load_settings
    from priormap_mapbuilder.worker import MapBuilderService
    from tests.support.procs import free_port

    settings = load_settings(
        jobs_dir=str(tmp_path / "jobs"),
        data_roots=[str(log_dirs[0].parent.parent)],
        pca_dir=str(tmp_path / "pca"),
        maptile_target=f"127.0.0.1:{free_port()}",
        default_reconstruction="oracle",
        zenoh_enabled=False,
    )
    return MapBuilderService(settings)


def test_shutdown_releases_the_running_job_and_cancel_stops_it(tmp_path: Path, log_dirs: list[Path]) -> None:
    service = _service(tmp_path, log_dirs)
    events: list[str] = []
    service.add_listener(lambda kind, record, extra: events.append(kind))
    options = {"cameras": ["ring_front_left"], "frames_per_chunk": 1, "max_frames": 3}
    job = service.submit(str(log_dirs[0]), options)
    claimed = service.store.claim("w")
    assert claimed is not None
    service.stop()  # the next chunk boundary hands the job back
    assert service.run_job(claimed).state == "pending"
    record = service.get(job.job_id)
    assert record.state == "pending" and record.attempts == 0 and events[-1] == "released"
    claimed = service.store.claim("w")
    assert claimed is not None
    service.cancel(job.job_id)  # running: stops before the commit (the map-tile address is not even up)
    assert service.run_job(claimed).state == "cancelled"
    assert service.get(job.job_id).state == "cancelled" and events[-1] == "cancelled"
