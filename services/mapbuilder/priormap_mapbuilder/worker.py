"""The map-builder service object: job submission and queries, and the worker loop that runs jobs.

Transports (gRPC, Zenoh) are thin adapters over `MapBuilderService`; events (submitted, started,
progress, succeeded, failed, cancelled, released) go to listeners, which the Zenoh adapter publishes.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from priormap.errors import FailedPrecondition, InvalidArgument, PriormapError
from priormap.transport import ClientTls
from priormap_client.errors import ServiceUnavailable
from priormap_mapbuilder.builder import BuilderEnvironment, IngestOptions, LayerWriter, build_drive, summary
from priormap_mapbuilder.consistency import ConsistencyConfig
from priormap_mapbuilder.drive import resolve_log_dir
from priormap_mapbuilder.jobs import JobRecord, JobStore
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

    def __init__(self, settings: MapBuilderSettings, store: JobStore | None = None) -> None:
        self.settings = settings
        self.store = store or JobStore(settings.jobs_dir, settings.lease_timeout_s, settings.max_attempts)
        self.env = environment(settings)
        self.worker_id = settings.worker_id or f"{socket.gethostname()}-{os.getpid()}"
        maptile_tls = ClientTls(settings.maptile_tls_ca_file) if settings.maptile_tls_ca_file else None
        self.writer = LayerWriter(
            settings.maptile_target, settings.maptile_token.get_secret_value(), tls=maptile_tls
        )
        self._listeners: list[Listener] = []
        self._stop = threading.Event()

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
        record, created = self.store.submit(str(real), parsed.to_json())
        if created:
            self._emit("submitted", record)
        return record

    def get(self, job_id: str) -> JobRecord:
        """A job's record."""
        return self.store.get(job_id)

    def list_jobs(self, state: str = "") -> list[JobRecord]:
        """Jobs, optionally of one state."""
        return self.store.list_jobs((state,)) if state else self.store.list_jobs()

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a job."""
        record = self.store.cancel(job_id)
        if record.state == "cancelled":
            self._emit("cancelled", record)
        return record

    # ---------------------------------------------------------------- worker

    def stop(self) -> None:
        """Ask the loop to stop; a running job is given back to the queue at its next chunk."""
        self._stop.set()

    def run_forever(self) -> None:
        """Recover expired leases, claim and run jobs until `stop()`."""
        while not self._stop.is_set():
            for job_id in self.store.recover_expired():
                log.warning("job %s lost its worker; requeued or failed", job_id)
            record = self.store.claim(self.worker_id)
            if record is None:
                self._stop.wait(self.settings.poll_interval_s)
                continue
            self.run_job(record)

    def run_job(self, record: JobRecord) -> JobRecord:
        """Build and write one claimed job; the final state is stored and emitted."""
        self._emit("started", record)
        progress = {"done": 0, "total": 0}
        beat_stop = threading.Event()

        def heartbeat() -> None:
            while not beat_stop.wait(self.settings.heartbeat_interval_s):
                self.store.heartbeat(record.job_id, self.worker_id, progress["done"], progress["total"])

        def on_progress(done: int, total: int, counts: StageCounts) -> None:
            progress.update(done=done, total=total)
            self.store.heartbeat(record.job_id, self.worker_id, done, total)
            self._emit("progress", record, chunks_done=done, chunks_total=total, counts=counts.to_json())
            self._check_stop(record)

        beater = threading.Thread(target=heartbeat, name=f"lease-{record.job_id[:8]}", daemon=True)
        beater.start()
        try:
            options = IngestOptions.from_json(record.options)
            built = build_drive(record.log_dir, options, self.env, on_progress)
            self._check_stop(record)
            written = self.writer.write(built, cancelled=lambda: self.store.cancel_requested(record.job_id))
            result = summary(built, written)
            final = self.store.finish(
                record,
                "succeeded",
                result=result,
                chunks_done=progress["done"],
                chunks_total=progress["total"],
                worker_id=self.worker_id,
            )
        except _Stop as stop:
            if stop.reason == "cancelled":
                final = self.store.finish(record, "cancelled", worker_id=self.worker_id)
            else:
                self.store.release(record)
                self._emit("released", record)
                return replace(record, state="pending")
        except ServiceUnavailable as exc:  # the map-tile service is down: retry later, up to max_attempts
            if record.attempts < self.settings.max_attempts:
                log.warning("job %s: map-tile unavailable (%s); requeued", record.job_id, exc)
                self.store.release(record, count_attempt=True)
                self._emit("retrying", record, error={"field": exc.field, "message": exc.message})
                return replace(record, state="pending")
            final = self.store.finish(
                record, "failed", error_field=exc.field, error_message=exc.message, worker_id=self.worker_id
            )
        except PriormapError as exc:
            if exc.field == "job" and self.store.cancel_requested(record.job_id):
                final = self.store.finish(record, "cancelled", worker_id=self.worker_id)
            else:
                final = self.store.finish(
                    record,
                    "failed",
                    error_field=exc.field,
                    error_message=exc.message,
                    worker_id=self.worker_id,
                )
        except Exception as exc:  # a bug or an unavailable map-tile service: record it, keep the worker alive
            log.error("job %s crashed:\n%s", record.job_id, traceback.format_exc())
            final = self.store.finish(
                record,
                "failed",
                error_field="internal",
                error_message=f"{type(exc).__name__}: {exc}",
                worker_id=self.worker_id,
            )
        finally:
            beat_stop.set()
            beater.join(timeout=5.0)
        self._emit(final.state, final)
        return final

    def _check_stop(self, record: JobRecord) -> None:
        if self.store.cancel_requested(record.job_id):
            raise _Stop("cancelled")
        if self._stop.is_set():
            raise _Stop("shutdown")


def wait_for(service: MapBuilderService, job_id: str, timeout_s: float) -> JobRecord:
    """Poll a job until it is final (tests and the CLI)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = service.get(job_id)
        if record.state in ("succeeded", "failed", "cancelled"):
            return record
        time.sleep(0.1)
    raise FailedPrecondition("job_id", f"job {job_id} did not finish in {timeout_s} s")
