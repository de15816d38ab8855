"""Durable job store in a directory shared by every worker; claims are atomic renames.

Layout under `jobs_dir`: `pending/<id>.json` (queued), `running/<id>.json` plus `running/<id>.lease`
(heartbeat and progress of the worker that holds it), `succeeded/`, `failed/`, `cancelled/` (final records)
`cancel/<id>` (a cancellation request) and `active/<hash>` (the job id of the pending or running job for one
(drive, options), created exclusively, so concurrent submissions of the same drive make one job). A worker
claims a job by renaming it from `pending/` to `running/`: exactly one rename succeeds, so no job runs twice
at once. A running job whose lease has not been renewed for `lease_timeout_s` (its worker died) is renamed
back to `pending/` and retried, at most `max_attempts` times. Every file is written to a temporary name and
renamed, so a crash never leaves a half-written record. Layers become visible only through the map-tile
service's atomic traversal commit, and a retried job recommits the same traversal id, so a crash between
commit and `succeeded/` costs a rebuild, never a duplicate or a half-visible traversal.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound

STATES = ("pending", "running", "succeeded", "failed", "cancelled")
FINAL_STATES = ("succeeded", "failed", "cancelled")


@dataclass(frozen=True)
class JobRecord:
    """One job as stored."""

    job_id: str
    log_dir: str
    options: dict[str, Any]
    state: str = "pending"
    attempts: int = 0
    submitted_time_ns: int = 0
    started_time_ns: int = 0
    finished_time_ns: int = 0
    worker_id: str = ""
    chunks_done: int = 0
    chunks_total: int = 0
    error_field: str = ""
    error_message: str = ""
    result: dict[str, Any] = field(default_factory=dict)
    dedupe_key: str = ""

    def to_json(self) -> dict[str, Any]:
        """Stored form."""
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> JobRecord:
        """Inverse of `to_json`."""
        return cls(**data)


def _now_ns() -> int:
    return time.time_ns()


class JobStore:
    """The job directory."""

    def __init__(self, root: Path | str, lease_timeout_s: float = 30.0, max_attempts: int = 3) -> None:
        self.root = Path(root)
        self.lease_timeout_s = lease_timeout_s
        self.max_attempts = max_attempts
        for name in (*STATES, "cancel", "active"):
            (self.root / name).mkdir(parents=True, exist_ok=True)

    # ----------------------------------------------------------------- files

    def _path(self, state: str, job_id: str, suffix: str = ".json") -> Path:
        return self.root / state / f"{job_id}{suffix}"

    def _write(self, path: Path, data: dict[str, Any]) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".tmp-")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(data, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @staticmethod
    def _read(path: Path) -> dict[str, Any] | None:
        try:
            data: dict[str, Any] = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        return data

    @staticmethod
    def _check_id(job_id: str) -> str:
        try:
            uuid.UUID(hex=job_id)
        except (ValueError, TypeError) as exc:
            raise InvalidArgument("job_id", f"{job_id!r} is not a job id") from exc
        return job_id

    # ------------------------------------------------------------------- API

    def submit(self, log_dir: str, options: dict[str, Any]) -> tuple[JobRecord, bool]:
        """Queue a job; returns (record, created).

        While a job for the same drive and options is pending or running, it is returned instead: an
        exclusive marker file `active/<hash>` makes this atomic across workers (several workers receive the
        same Zenoh submission).
        """
        key = hashlib.sha256(json.dumps([log_dir, options], sort_keys=True).encode()).hexdigest()[:32]
        marker = self.root / "active" / key
        for _ in range(200):
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                existing = self._active_job(marker)
                if existing is not None:
                    return existing, False
                time.sleep(0.01)  # being created, or stale and being removed
                continue
            record = JobRecord(
                uuid.uuid4().hex, log_dir, options, submitted_time_ns=_now_ns(), dedupe_key=key
            )
            self._write(self._path("pending", record.job_id), record.to_json())
            with os.fdopen(fd, "w") as f:
                f.write(record.job_id)
            return record, True
        raise FailedPrecondition("jobs_dir", f"cannot create a job marker in {marker.parent}")

    def _active_job(self, marker: Path) -> JobRecord | None:
        """The pending/running job a marker names; a marker of a finished job is removed."""
        try:
            job_id = marker.read_text().strip()
            age_s = (_now_ns() - marker.stat().st_mtime_ns) / 1e9
        except FileNotFoundError:
            return None
        if not job_id:
            if age_s > 10.0:  # its creator died before writing it
                marker.unlink(missing_ok=True)
            return None
        try:
            record = self.get(job_id)
        except NotFound:
            return None
        if record.state in FINAL_STATES:
            self._drop_marker(record)
            return None
        return record

    def _drop_marker(self, record: JobRecord) -> None:
        if not record.dedupe_key:
            return
        marker = self.root / "active" / record.dedupe_key
        with contextlib.suppress(FileNotFoundError):
            if marker.read_text().strip() == record.job_id:
                marker.unlink()

    def get(self, job_id: str) -> JobRecord:
        """The current record of a job (with live progress while running)."""
        self._check_id(job_id)
        for state in STATES:
            data = self._read(self._path(state, job_id))
            if data is not None:
                record = replace(JobRecord.from_json(data), state=state)
                if state == "running":
                    lease = self._read(self._path("running", job_id, ".lease")) or {}
                    record = replace(
                        record,
                        worker_id=str(lease.get("worker_id", record.worker_id)),
                        chunks_done=int(lease.get("chunks_done", 0)),
                        chunks_total=int(lease.get("chunks_total", 0)),
                    )
                return record
        raise NotFound("job_id", f"no job {job_id}")

    def list_jobs(self, states: tuple[str, ...] = STATES) -> list[JobRecord]:
        """Jobs in the given states, oldest submission first."""
        out = []
        for state in states:
            for path in (self.root / state).glob("*.json"):
                try:
                    out.append(self.get(path.stem))
                except NotFound:  # moved on meanwhile
                    continue
        return sorted(out, key=lambda r: (r.submitted_time_ns, r.job_id))

    def claim(self, worker_id: str) -> JobRecord | None:
        """Take the oldest pending job (atomic rename); None when there is none."""
        for record in self.list_jobs(("pending",)):
            src, dst = self._path("pending", record.job_id), self._path("running", record.job_id)
            try:
                os.rename(src, dst)
            except FileNotFoundError:
                continue  # another worker was faster
            claimed = replace(
                record,
                state="running",
                attempts=record.attempts + 1,
                worker_id=worker_id,
                started_time_ns=_now_ns(),
            )
            self._write(dst, claimed.to_json())
            self.heartbeat(claimed.job_id, worker_id)
            return claimed
        return None

    def heartbeat(self, job_id: str, worker_id: str, chunks_done: int = 0, chunks_total: int = 0) -> None:
        """Renew the lease of a running job and record its progress (no-op once the job left `running/`)."""
        if not self._path("running", job_id).exists():
            return
        self._write(
            self._path("running", job_id, ".lease"),
            {
                "worker_id": worker_id,
                "heartbeat_ns": _now_ns(),
                "chunks_done": chunks_done,
                "chunks_total": chunks_total,
            },
        )

    def finish(self, record: JobRecord, state: str, **changes: Any) -> JobRecord:
        """Move a running job to a final state (the final record is written before the running one goes)."""
        if state not in FINAL_STATES:
            raise ValueError(state)
        final = replace(record, state=state, finished_time_ns=_now_ns(), **changes)
        self._write(self._path(state, record.job_id), final.to_json())
        self._path("running", record.job_id).unlink(missing_ok=True)
        self._path("running", record.job_id, ".lease").unlink(missing_ok=True)
        self._path("cancel", record.job_id, "").unlink(missing_ok=True)
        self._drop_marker(final)
        return final

    def release(self, record: JobRecord, count_attempt: bool = False) -> None:
        """Give a running job back to the queue: on shutdown (the attempt does not count) or for a retry."""
        attempts = record.attempts if count_attempt else max(0, record.attempts - 1)
        queued = replace(record, state="pending", attempts=attempts, worker_id="")
        self._write(self._path("running", record.job_id), queued.to_json())
        os.rename(self._path("running", record.job_id), self._path("pending", record.job_id))
        self._path("running", record.job_id, ".lease").unlink(missing_ok=True)

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a pending job now, or ask the worker of a running one to stop before its commit."""
        record = self.get(job_id)
        if record.state in FINAL_STATES:
            raise FailedPrecondition("job_id", f"job {job_id} is already {record.state}")
        if record.state == "pending":
            try:
                os.rename(self._path("pending", job_id), self._path("cancelled", job_id))
            except FileNotFoundError:
                return self.cancel(job_id)  # claimed meanwhile
            final = replace(record, state="cancelled", finished_time_ns=_now_ns())
            self._write(self._path("cancelled", job_id), final.to_json())
            self._drop_marker(final)
            return final
        self._path("cancel", job_id, "").write_text("")
        return record

    def cancel_requested(self, job_id: str) -> bool:
        """Whether someone asked to cancel a running job."""
        return self._path("cancel", job_id, "").exists()

    def recover_expired(self) -> list[str]:
        """Requeue running jobs whose lease expired (or fail them after `max_attempts`); returns their ids."""
        recovered = []
        now = _now_ns()
        for stale in list(self.root.glob(".requeue-*")):  # a recoverer died between its two renames
            with contextlib.suppress(FileNotFoundError):
                if now - stale.stat().st_mtime_ns > self.lease_timeout_s * 1e9:
                    os.rename(stale, self._path("pending", stale.name.split("-")[1]))
        for path in list((self.root / "running").glob("*.json")):
            job_id = path.stem
            lease = self._read(self._path("running", job_id, ".lease"))
            beat = int(lease["heartbeat_ns"]) if lease else int(path.stat().st_mtime_ns)
            if now - beat < self.lease_timeout_s * 1e9:
                continue
            data = self._read(path)
            if data is None:
                continue
            record = replace(JobRecord.from_json(data), state="running")
            if record.attempts >= self.max_attempts:
                self.finish(
                    record,
                    "failed",
                    error_field="worker",
                    error_message=f"worker lost {record.attempts} times (last: {record.worker_id})",
                )
            else:
                requeue = self.root / f".requeue-{job_id}-{uuid.uuid4().hex}"
                try:
                    os.rename(path, requeue)  # only one recovering worker wins this rename
                except FileNotFoundError:
                    continue
                self._path("running", job_id, ".lease").unlink(missing_ok=True)
                self._write(requeue, replace(record, state="pending", worker_id="").to_json())
                os.rename(requeue, self._path("pending", job_id))
            recovered.append(job_id)
        return recovered

    def __iter__(self) -> Iterator[JobRecord]:
        return iter(self.list_jobs())
