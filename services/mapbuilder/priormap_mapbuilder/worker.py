"""The map-builder service object: job submission and queries, and the worker loop that runs jobs.

Jobs go through the JetStream queue of `nats_queue.py`. Transports (gRPC, Zenoh) are thin adapters over
`MapBuilderService`; events (submitted, started, progress, retrying, succeeded, failed, cancelled,
released) go to listeners, which the Zenoh adapter publishes.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from priormap.errors import FailedPrecondition, InvalidArgument, PriormapError
from priormap.transport import ClientTls
from priormap_client.errors import ServiceUnavailable
from priormap_mapbuilder.builder import BuilderEnvironment, IngestOptions, LayerWriter, build_drive, summary
from priormap_mapbuilder.consistency import ConsistencyConfig
from priormap_mapbuilder.drive import resolve_log_dir
from priormap_mapbuilder.jobs import FINAL_STATES, Claim, JobRecord, LeaseLost, QueueConfig, QueueUnavailable
from priormap_mapbuilder.nats_queue import JobQueue
from priormap_mapbuilder.pipeline import BuildConfig, StageCounts
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig
from priormap_mapbuilder.settings import MapBuilderSettings

log = logging.getLogger("priormap.mapbuilder")

Listener = Callable[[str, JobRecord, dict[str, Any]], None]


class _Stop(Exception):
    """Raised inside a build when the worker shuts down or the job is cancelled."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def environment(settings: MapBuilderSettings) -> BuilderEnvironment:
    """The builder environment a worker's settings describe."""
    return BuilderEnvironment(
        data_roots=tuple(Path(r) for r in settings.data_roots),
        cities=tuple(settings.cities),
        pca_dir=Path(settings.pca_dir),
        pi3x_weights=Path(settings.pi3x_weights) if settings.pi3x_weights else None,
        dinov3_weights=Path(settings.dinov3_weights) if settings.dinov3_weights else None,
        device=settings.device,
        build=BuildConfig(
            descriptor_dim=settings.descriptor_dim,
            consistency=ConsistencyConfig(min_views=settings.min_consistent_views, device=settings.device),
        ),
        planesweep=PlaneSweepConfig(num_planes=settings.planesweep_planes),
    )


class MapBuilderService:
    """Submits, lists and cancels jobs; runs them one at a time in `run_forever`."""

    def __init__(self, settings: MapBuilderSettings, queue: JobQueue | None = None) -> None:
        self.settings = settings
        self.queue = queue if queue is not None else JobQueue(queue_config(settings)).connect()
        self.env = environment(settings)
        self.worker_id = settings.worker_id or f"{socket.gethostname()}-{os.getpid()}"
        maptile_tls = ClientTls(settings.maptile_tls_ca_file) if settings.maptile_tls_ca_file else None
        self.writer = LayerWriter(
            settings.maptile_target,
            settings.maptile_token.get_secret_value(),
            tls=maptile_tls,
            detect=settings.detect_changes,
        )
        self._listeners: list[Listener] = []
        self._stop = threading.Event()

    def close(self) -> None:
        """Close the job queue's connection."""
        self.queue.close()

    # ---------------------------------------------------------------- events

    def add_listener(self, listener: Listener) -> None:
        """Call `listener(kind, record, extra)` on every job event."""
        self._listeners.append(listener)

    def _emit(self, kind: str, record: JobRecord, **extra: Any) -> None:
        for listener in self._listeners:
            try:
                listener(kind, record, extra)
            except Exception:  # a broken transport must not fail the job
                log.exception("job event listener failed")

    # ------------------------------------------------------------------- API

    def submit(self, log_dir: str, options: dict[str, Any]) -> JobRecord:
        """Validate a request (path confined to the data roots, options known) and queue it."""
        if not log_dir:
            raise InvalidArgument("log_dir", "is required")
        real = resolve_log_dir(log_dir, self.env.data_roots)
        defaults = {
            "reconstruction": self.settings.default_reconstruction,
            "features": self.settings.default_features,
        }
        merged = {**defaults, **{k: v for k, v in options.items() if v not in ("", 0, None, [], ())}}
        parsed = IngestOptions.from_json(merged)
        record, created = self.queue.submit(str(real), parsed.to_json())
        if created:
            self._emit("submitted", record)
        return record

    def get(self, job_id: str) -> JobRecord:
        """A job's record."""
        return self.queue.get(job_id)

    def list_jobs(self, state: str = "") -> list[JobRecord]:
        """Jobs, optionally of one state."""
        return self.queue.list_jobs((state,)) if state else self.queue.list_jobs()

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a job."""
        record = self.queue.cancel(job_id)
        if record.state == "cancelled":
            self._emit("cancelled", record)
        return record

    # ---------------------------------------------------------------- worker

    def stop(self) -> None:
        """Ask the loop to stop; a running job is given back to the queue at its next chunk."""
        self._stop.set()

    def run_forever(self) -> None:
        """Pull jobs from the queue and run them until `stop()`; rides out NATS outages."""
        while not self._stop.is_set():
            try:
                claim = self.queue.claim(self.worker_id, self.settings.poll_interval_s)
            except QueueUnavailable as exc:
                log.warning("job queue unavailable (%s); retrying", exc.message)
                self._stop.wait(self.settings.poll_interval_s)
                continue
            if claim is not None:
                self.run_job(claim)

    def run_job(self, claim: Claim) -> JobRecord:
        """Run one delivered job; the outcome is stored and emitted and the message settled.

        A delivery beyond `max_attempts` (its workers were lost every time) is recorded as failed without
        running. A job delivered to another worker meanwhile (this worker's lease expired) is left to it.
        """
        try:
            return self._settle(claim)
        except LeaseLost:
            log.warning("job %s was delivered to another worker meanwhile; left to it", claim.record.job_id)
        except QueueUnavailable as exc:
            log.error(
                "job %s: the queue is unavailable (%s); it will be delivered again", claim.record.job_id, exc
            )
        return claim.record

    def _settle(self, claim: Claim) -> JobRecord:
        record = claim.record
        if self._cancel_requested(record.job_id):
            final = self._finish(claim, "cancelled")
        elif record.attempts > self.settings.max_attempts:
            lost = f"worker lost {record.attempts - 1} times (last: {claim.previous_worker or 'unknown'})"
            final = self._finish(claim, "failed", error_field="worker", error_message=lost)
        else:
            self._emit("started", record)
            final = self._attempt(claim)
        if final.state in FINAL_STATES:
            self._emit(final.state, final)
        return final

    def _attempt(self, claim: Claim) -> JobRecord:
        """Build and write the job, with the lease renewed meanwhile; returns its new record."""
        record = claim.record
        beat_stop = threading.Event()
        beater = threading.Thread(
            target=self._heartbeats, args=(claim, beat_stop), name=f"lease-{record.job_id[:8]}", daemon=True
        )
        beater.start()
        try:
            options = IngestOptions.from_json(record.options)
            built = build_drive(
                record.log_dir, options, self.env, lambda d, t, c: self._progress(claim, d, t, c)
            )
            self._check_stop(claim)
            written = self.writer.write(built, cancelled=lambda: self._cancel_requested(record.job_id))
            return self._finish(claim, "succeeded", result=summary(built, written))
        except _Stop as stop:
            if stop.reason == "cancelled":
                return self._finish(claim, "cancelled")
            queued = self.queue.release(claim)
            self._emit("released", queued)
            return queued
        except (LeaseLost, QueueUnavailable):
            raise
        except ServiceUnavailable as exc:  # the map-tile service is down: retry later, up to max_attempts
            return self._unavailable(claim, exc)
        except PriormapError as exc:
            if exc.field == "job" and self._cancel_requested(record.job_id):
                return self._finish(claim, "cancelled")
            return self._finish(claim, "failed", error_field=exc.field, error_message=exc.message)
        except Exception as exc:  # a bug: record it, keep the worker alive
            log.error("job %s crashed:\n%s", record.job_id, traceback.format_exc())
            message = f"{type(exc).__name__}: {exc}"
            return self._finish(claim, "failed", error_field="internal", error_message=message)
        finally:
            beat_stop.set()
            beater.join(timeout=5.0)

    def _unavailable(self, claim: Claim, exc: ServiceUnavailable) -> JobRecord:
        if claim.record.attempts >= self.settings.max_attempts:
            return self._finish(claim, "failed", error_field=exc.field, error_message=exc.message)
        log.warning("job %s: map-tile unavailable (%s); retried later", claim.record.job_id, exc)
        queued = self.queue.retry(claim, self.settings.retry_delay_s, exc.field, exc.message)
        self._emit("retrying", queued, error={"field": exc.field, "message": exc.message})
        return queued

    def _finish(self, claim: Claim, state: str, **changes: Any) -> JobRecord:
        """Store a final state; rides out a short NATS outage (up to the lease) before giving up."""
        deadline = time.monotonic() + self.settings.lease_timeout_s
        changes.setdefault("worker_id", self.worker_id)
        while True:
            try:
                return self.queue.finish(claim, state, **changes)
            except QueueUnavailable:
                if time.monotonic() > deadline:
                    raise
                time.sleep(min(1.0, self.settings.poll_interval_s))

    def _heartbeats(self, claim: Claim, stop: threading.Event) -> None:
        while not stop.wait(self.settings.heartbeat_interval_s):
            try:
                self.queue.heartbeat(claim)
            except QueueUnavailable as exc:
                log.warning("job %s: lease not renewed (%s)", claim.record.job_id, exc.message)

    def _progress(self, claim: Claim, done: int, total: int, counts: StageCounts) -> None:
        try:
            self.queue.update(claim, chunks_done=done, chunks_total=total)
        except QueueUnavailable as exc:
            log.warning("job %s: progress not stored (%s)", claim.record.job_id, exc.message)
        self._emit("progress", claim.record, chunks_done=done, chunks_total=total, counts=counts.to_json())
        self._check_stop(claim)

    def _cancel_requested(self, job_id: str) -> bool:
        try:
            return self.queue.cancel_requested(job_id)
        except QueueUnavailable:
            return False

    def _check_stop(self, claim: Claim) -> None:
        if self._cancel_requested(claim.record.job_id):
            raise _Stop("cancelled")
        if self._stop.is_set():
            raise _Stop("shutdown")


def queue_config(settings: MapBuilderSettings) -> QueueConfig:
    """The job queue's configuration from the worker's settings."""
    return QueueConfig(
        servers=tuple(s.strip() for s in settings.nats_url.split(",") if s.strip()),
        stream=settings.nats_stream,
        consumer=settings.nats_consumer,
        bucket=settings.nats_bucket,
        replicas=settings.nats_replicas,
        lease_timeout_s=settings.lease_timeout_s,
        max_attempts=settings.max_attempts,
        duplicate_window_s=settings.duplicate_window_s,
        record_ttl_s=settings.job_record_ttl_s,
        token=settings.nats_token.get_secret_value(),
        creds_file=settings.nats_creds_file,
        tls_ca_file=settings.nats_tls_ca_file,
        tls_cert_file=settings.nats_tls_cert_file,
        tls_key_file=settings.nats_tls_key_file,
        connect_timeout_s=settings.nats_connect_timeout_s,
        op_timeout_s=settings.nats_op_timeout_s,
    )


def wait_for(service: MapBuilderService, job_id: str, timeout_s: float) -> JobRecord:
    """Poll a job until it is final (tests and the CLI)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = service.get(job_id)
        if record.state in FINAL_STATES:
            return record
        time.sleep(0.1)
    raise FailedPrecondition("job_id", f"job {job_id} did not finish in {timeout_s} s")
