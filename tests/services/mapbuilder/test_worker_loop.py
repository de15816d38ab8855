"""The service object's handling of delivered jobs (in process, a real nats-server): retries with an error,
a poisoned job that ends failed, release on shutdown, cancellation of a running job."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from priormap.processes import NatsServer
from priormap_mapbuilder.jobs import Claim
from priormap_mapbuilder.settings import load_settings
from priormap_mapbuilder.worker import MapBuilderService
from tests.support.procs import free_port

pytestmark = pytest.mark.timeout(180)
OPTIONS = {"cameras": ["ring_front_left"], "frames_per_chunk": 1, "max_frames": 3}


@pytest.fixture
def make_service(tmp_path: Path, log_dirs: list[Path], nats: NatsServer) -> Iterator[Any]:
    services: list[MapBuilderService] = []

    def make(**overrides: Any) -> MapBuilderService:
        settings = load_settings(
            nats_url=nats.url,
            data_roots=[str(log_dirs[0].parent.parent)],
            pca_dir=str(tmp_path / "pca"),
            maptile_target=f"127.0.0.1:{free_port()}",  # nothing listens there
            default_reconstruction="oracle",
            zenoh_enabled=False,
            retry_delay_s=0.0,
            **overrides,
        )
        service = MapBuilderService(settings)
        service.writer.timeout_s = 2.0
        services.append(service)
        return service

    yield make
    for service in services:
        service.close()


def _claim(service: MapBuilderService, timeout_s: float = 5.0) -> Claim:
    claim = service.queue.claim("w", timeout_s)
    assert claim is not None
    return claim


def test_unreachable_maptile_is_retried_then_failed_with_its_error(
    make_service: Any, log_dirs: list[Path]
) -> None:
    service = make_service(max_attempts=2)
    events: list[str] = []
    service.add_listener(lambda kind, record, extra: events.append(kind))
    job = service.submit(str(log_dirs[0]), {**OPTIONS, "frames_per_chunk": 3})
    first = service.run_job(_claim(service))
    assert first.state == "pending" and events[-1] == "retrying", first
    retried = service.get(job.job_id)
    assert retried.state == "pending" and retried.error_field == "UNAVAILABLE"
    second = _claim(service)
    assert second.record.attempts == 2
    final = service.run_job(second)
    assert final.state == "failed" and final.error_field == "UNAVAILABLE" and job.job_id == final.job_id
    assert events[-1] == "failed" and service.queue.backlog() == (0, 0)


def test_a_job_whose_workers_die_ends_failed_after_max_deliver(
    make_service: Any, log_dirs: list[Path]
) -> None:
    service = make_service(max_attempts=2, lease_timeout_s=0.5, heartbeat_interval_s=0.2)
    job = service.submit(str(log_dirs[0]), OPTIONS)
    for _ in range(2):  # each delivery's worker dies before acknowledging anything
        _claim(service)
        time.sleep(0.6)
    final = service.run_job(_claim(service))  # the delivery beyond max_attempts runs nothing
    assert final.state == "failed" and final.error_field == "worker"
    assert "lost 2 times" in final.error_message and service.get(job.job_id).state == "failed"
    assert service.queue.claim("w", 1.0) is None and service.queue.backlog() == (0, 0)


def test_shutdown_releases_the_running_job_and_cancel_stops_it(
    make_service: Any, log_dirs: list[Path]
) -> None:
    service = make_service()
    events: list[str] = []
    service.add_listener(lambda kind, record, extra: events.append(kind))
    job = service.submit(str(log_dirs[0]), OPTIONS)
    claimed = _claim(service)
    service.stop()  # the next chunk boundary hands the job back
    assert service.run_job(claimed).state == "pending"
    record = service.get(job.job_id)
    assert record.state == "pending" and record.attempts == 0 and events[-1] == "released"
    claimed = _claim(service)
    assert claimed.record.attempts == 1
    service.cancel(job.job_id)  # running: stops before the commit (the map-tile address is not even up)
    assert service.run_job(claimed).state == "cancelled"
    assert service.get(job.job_id).state == "cancelled" and events[-1] == "cancelled"
    assert service.queue.backlog() == (0, 0)
