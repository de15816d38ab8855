"""Durable job queue of the map builder on NATS JetStream, shared by every worker on every machine.

The embedded default (one local `nats-server`) and a cluster are the same code path:

- The stream `stream` (work-queue retention, file storage, `replicas` copies) holds one message per
  queued job on one subject. All workers pull from one durable consumer, so a message is delivered to one
  worker at a time and more workers on more machines simply pull more.
- The lease is the consumer's ack wait (`lease_timeout_s`): a running worker sends in-progress acks as its
  heartbeat. A worker that dies (even by SIGKILL) stops acking and the message is delivered again after
  the ack wait. The consumer's `max_deliver` is `max_attempts + 1`: a delivery beyond `max_attempts`
  does not run the job, it records it as failed (its worker was lost every time), so a poisoned job ends
  failed with its error and is never retried forever.
- Job records (state, progress, result, error) live in the KV bucket `bucket` under `job.<id>`, and every
  write of a running job is a compare-and-set on the revision its worker last wrote: a worker whose job
  was delivered to another after its lease expired finds out at its next write and stops (`LeaseLost`).
  A record names the stream sequence of the message that carries its job; a delivery of any other
  message for the same job (a duplicate beyond the de-duplication window) is dropped, so two workers
  never run one job at once.
- Submissions of the same (drive, options) make one job: the key `active.<hash>` names the job that is
  pending or running for them (created by compare-and-set, so concurrent submitters agree), and messages
  carry the job id as `Nats-Msg-Id`, so a publish retried within the stream's de-duplication window is
  stored once. The KV key keeps the job's state beyond that window.
- Cancellation: a pending job's record becomes `cancelled` (and its message is deleted); a running job gets
  the key `cancel.<id>`, which its worker reads at every chunk and before its commit.

A submission is accepted once the stream has stored its message (the server acknowledged the publish), so
a restart of the server (file storage) loses none. A submitter that dies between its steps leaves a
marker or a record that the next submission of the same drive completes after `STALE_S`. Layers become
visible only through the map-tile service's atomic traversal commit and a retried job recommits the same
traversal id, so a worker lost between commit and ack costs a rebuild, never a duplicate.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import uuid
from collections.abc import Coroutine
from dataclasses import replace
from typing import Any, TypeVar

import nats
import nats.errors
import nats.js.errors
from nats.aio.client import Client
from nats.aio.msg import Msg
from nats.js import JetStreamContext
from nats.js.kv import KeyValue

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap_mapbuilder.jobs import (
    FINAL_STATES,
    STATES,
    Claim,
    JobRecord,
    LeaseLost,
    QueueConfig,
    QueueUnavailable,
    check_job_id,
    dedupe_key,
)
from priormap_mapbuilder.nats_connection import (
    LoopThread,
    connect_options,
    ensure_bucket,
    ensure_consumer,
    ensure_stream,
)

log = logging.getLogger("priormap.mapbuilder.jobs")
T = TypeVar("T")

STALE_S = 10.0  # a submitter silent this long between its steps has died; the next submission finishes
_CAS_TRIES = 50


def _now_ns() -> int:
    return time.time_ns()


def _age_s(time_ns: int) -> float:
    return (_now_ns() - time_ns) / 1e9


def _body(record: JobRecord, attempts_before: int) -> bytes:
    """The stream message of a job: what a worker needs to recreate its record."""
    return json.dumps(
        {
            "job_id": record.job_id,
            "log_dir": record.log_dir,
            "options": record.options,
            "dedupe_key": record.dedupe_key,
            "submitted_time_ns": record.submitted_time_ns,
            "attempts_before": attempts_before,
        }
    ).encode()


def _record_of_body(body: dict[str, Any]) -> JobRecord:
    return JobRecord(
        check_job_id(str(body["job_id"])),
        str(body["log_dir"]),
        dict(body["options"]),
        submitted_time_ns=int(body.get("submitted_time_ns", 0)),
        dedupe_key=str(body.get("dedupe_key", "")),
    )


class JobQueue:
    """The job queue: a blocking API over one NATS connection, safe to call from any thread."""

    def __init__(self, config: QueueConfig) -> None:
        self.config = config
        self._loop = LoopThread()
        self._nc: Client | None = None
        self._js: JetStreamContext | None = None
        self._kv: KeyValue | None = None
        self._sub: JetStreamContext.PullSubscription | None = None

    # ------------------------------------------------------------ connection

    def connect(self) -> JobQueue:
        """Connect and create (or update) the stream, the consumer and the bucket; returns self."""
        timeout = self.config.connect_timeout_s + 2 * self.config.op_timeout_s
        try:
            self._run(self._connect(), timeout)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Drain the connection and stop the loop thread."""
        if self._nc is not None:
            with contextlib.suppress(Exception):
                self._loop.run(self._nc.close(), self.config.op_timeout_s)
            self._nc = None
        self._loop.close()

    def __enter__(self) -> JobQueue:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, coro: Coroutine[Any, Any, T], timeout_s: float | None = None) -> T:
        """Run a coroutine on the loop thread; NATS failures become QueueUnavailable."""
        try:
            return self._loop.run(self._guard(coro), timeout_s or 3 * self.config.op_timeout_s)
        except RuntimeError as exc:  # the loop is closed
            raise QueueUnavailable("nats_url", "the job queue is closed") from exc

    @staticmethod
    async def _guard(coro: Coroutine[Any, Any, T]) -> T:
        try:
            return await coro
        except (nats.errors.Error, TimeoutError, OSError) as exc:
            raise QueueUnavailable("nats_url", f"{type(exc).__name__}: {exc}") from exc

    async def _connect(self) -> None:
        c = self.config
        try:
            self._nc = await asyncio.wait_for(nats.connect(**connect_options(c)), c.connect_timeout_s)
        except TimeoutError as exc:
            raise QueueUnavailable(
                "nats_url", f"cannot reach {', '.join(c.servers)} in {c.connect_timeout_s:.0f} s"
            ) from exc
        self._js = self._nc.jetstream(timeout=c.op_timeout_s)
        await ensure_stream(self.js, c)
        await ensure_consumer(self.js, c)
        self._kv = await ensure_bucket(self.js, c)
        self._sub = await self._js.pull_subscribe_bind(c.consumer, c.stream)

    @property
    def js(self) -> JetStreamContext:
        """The JetStream context (after `connect`)."""
        if self._js is None:
            raise QueueUnavailable("nats_url", "the job queue is not connected")
        return self._js

    @property
    def kv(self) -> KeyValue:
        """The KV bucket of job records (after `connect`)."""
        if self._kv is None:
            raise QueueUnavailable("nats_url", "the job queue is not connected")
        return self._kv

    # ------------------------------------------------------------ records

    async def _entry(self, key: str) -> KeyValue.Entry | None:
        try:
            return await self.kv.get(key)
        except nats.js.errors.KeyNotFoundError:
            return None

    async def _record(self, job_id: str) -> tuple[JobRecord, int] | None:
        entry = await self._entry(f"job.{job_id}")
        if entry is None or not entry.value or entry.revision is None:
            return None
        return JobRecord.from_json(json.loads(entry.value)), entry.revision

    async def _create_record(self, record: JobRecord) -> bool:
        """Write a record that does not exist yet; False when one does."""
        try:
            await self.kv.create(f"job.{record.job_id}", record.encode())
        except nats.js.errors.KeyWrongLastSequenceError:
            return False
        return True

    async def _swap(self, record: JobRecord, revision: int) -> int | None:
        """Compare-and-set a record; its new revision, or None when another write came first."""
        try:
            return await self.kv.update(f"job.{record.job_id}", record.encode(), last=revision)
        except nats.js.errors.KeyWrongLastSequenceError:
            return None

    async def _drop_marker(self, record: JobRecord) -> None:
        """Remove `active.<hash>` if it still names this job (so the next submission makes a new job)."""
        if not record.dedupe_key:
            return
        key = f"active.{record.dedupe_key}"
        entry = await self._entry(key)
        if entry is None or not entry.value or json.loads(entry.value).get("job_id") != record.job_id:
            return
        with contextlib.suppress(nats.js.errors.KeyWrongLastSequenceError):
            await self.kv.delete(key, last=entry.revision)

    # ------------------------------------------------------------ submission

    def submit(self, log_dir: str, options: dict[str, Any]) -> tuple[JobRecord, bool]:
        """Queue a job; returns (record, created).

        While a job for the same drive and options is pending or running, that job is returned instead,
        across every worker and every submitter (several workers receive the same Zenoh submission).
        """
        return self._run(self._submit(log_dir, options))

    async def _submit(self, log_dir: str, options: dict[str, Any]) -> tuple[JobRecord, bool]:
        key = dedupe_key(log_dir, options)
        marker_key = f"active.{key}"
        deadline = time.monotonic() + self.config.op_timeout_s
        while time.monotonic() < deadline:
            entry = await self._entry(marker_key)
            if entry is not None and entry.value:
                holder = json.loads(entry.value)
                found = await self._holder(holder, log_dir, options, key)
                if found == "wait":
                    await asyncio.sleep(0.02)
                    continue
                if isinstance(found, JobRecord):
                    return found, False
            record = JobRecord(
                uuid.uuid4().hex, log_dir, options, submitted_time_ns=_now_ns(), dedupe_key=key
            )
            marker = json.dumps({"job_id": record.job_id, "time_ns": record.submitted_time_ns}).encode()
            try:
                if entry is None:
                    await self.kv.create(marker_key, marker)
                else:
                    await self.kv.update(marker_key, marker, last=entry.revision)
            except nats.js.errors.KeyWrongLastSequenceError:
                continue  # another submission of the same drive came first: look again
            return await self._enqueue(record), True
        raise QueueUnavailable("nats_url", f"could not record a submission in {self.config.op_timeout_s} s")

    async def _holder(
        self, holder: dict[str, Any], log_dir: str, options: dict[str, Any], key: str
    ) -> JobRecord | str | None:
        """The live job a marker names, "wait" while its submitter is still at work, None when stale."""
        job_id = str(holder.get("job_id", ""))
        found = await self._record(job_id)
        if found is None:
            if _age_s(int(holder.get("time_ns", 0))) < STALE_S:
                return "wait"
            # Its submitter died before writing the record: finish its work (idempotent).
            orphan = JobRecord(
                job_id, log_dir, options, submitted_time_ns=int(holder["time_ns"]), dedupe_key=key
            )
            return await self._enqueue(orphan)
        record, _ = found
        if record.state in FINAL_STATES:
            return None
        if (
            record.state == "pending"
            and record.stream_seq == 0
            and _age_s(record.submitted_time_ns) > STALE_S
        ):
            return await self._enqueue(record)  # its submitter may have died before the publish
        return record

    async def _enqueue(self, record: JobRecord) -> JobRecord:
        """Write the record (if absent), publish its message and note the message's stream sequence."""
        await self._create_record(record)
        ack = await self.js.publish(
            self.config.subject,
            _body(record, 0),
            headers={"Nats-Msg-Id": record.job_id},  # a repeated publish is stored once
        )
        await self._note_sequence(record.job_id, ack.seq)
        return replace(record, stream_seq=ack.seq)

    async def _note_sequence(self, job_id: str, seq: int) -> None:
        for _ in range(_CAS_TRIES):
            found = await self._record(job_id)
            if found is None or found[0].stream_seq != 0:
                return  # a worker bound the message already
            if await self._swap(replace(found[0], stream_seq=seq), found[1]) is not None:
                return

    # ------------------------------------------------------------ queries

    def get(self, job_id: str) -> JobRecord:
        """The current record of a job (with live progress while running)."""
        check_job_id(job_id)
        found = self._run(self._record(job_id))
        if found is None:
            raise NotFound("job_id", f"no job {job_id}")
        return found[0]

    def list_jobs(self, states: tuple[str, ...] = STATES) -> list[JobRecord]:
        """Jobs in the given states, oldest submission first."""
        records = self._run(self._all_records())
        chosen = [r for r in records if r.state in states]
        return sorted(chosen, key=lambda r: (r.submitted_time_ns, r.job_id))

    async def _all_records(self) -> list[JobRecord]:
        watcher = await self.kv.watch("job.*", ignore_deletes=True)
        out: list[JobRecord] = []
        try:
            async for entry in watcher:
                if entry is None:  # the end of the current values
                    break
                if entry.value:
                    out.append(JobRecord.from_json(json.loads(entry.value)))
        finally:
            await watcher.stop()  # type: ignore[no-untyped-call]  # untyped in nats-py
        return out

    def backlog(self) -> tuple[int, int]:
        """(messages not yet delivered, messages delivered and not yet acknowledged) of the consumer."""
        info = self._run(self.js.consumer_info(self.config.stream, self.config.consumer))
        return int(info.num_pending or 0), int(info.num_ack_pending or 0)

    # ------------------------------------------------------------ cancellation

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel a pending job now, or ask the worker of a running one to stop before its commit."""
        check_job_id(job_id)
        return self._run(self._cancel(job_id))

    async def _cancel(self, job_id: str) -> JobRecord:
        for _ in range(_CAS_TRIES):
            found = await self._record(job_id)
            if found is None:
                raise NotFound("job_id", f"no job {job_id}")
            record, revision = found
            if record.state in FINAL_STATES:
                raise FailedPrecondition("job_id", f"job {job_id} is already {record.state}")
            if record.state == "running":
                await self.kv.put(f"cancel.{job_id}", b"1")
                return record
            final = replace(record, state="cancelled", finished_time_ns=_now_ns(), worker_id="")
            if await self._swap(final, revision) is None:
                continue  # claimed or changed meanwhile: look again
            await self._drop_marker(final)
            if record.stream_seq:  # the message would be dropped on delivery anyway; spare the backlog
                with contextlib.suppress(nats.js.errors.Error):
                    await self.js.delete_msg(self.config.stream, record.stream_seq)
            return final
        raise QueueUnavailable("nats_url", f"job {job_id} kept changing; retry")

    def cancel_requested(self, job_id: str) -> bool:
        """Whether someone asked to cancel a running job."""
        return self._run(self._entry(f"cancel.{job_id}")) is not None

    # ------------------------------------------------------------ workers

    def claim(self, worker_id: str, timeout_s: float) -> Claim | None:
        """Wait up to `timeout_s` for a job and take it; None when none came.

        A delivery beyond `max_attempts` is returned too (its `record.attempts` says so): the caller
        records it as failed instead of running it.
        """
        return self._run(self._claim(worker_id, timeout_s), timeout_s + 3 * self.config.op_timeout_s)

    async def _claim(self, worker_id: str, timeout_s: float) -> Claim | None:
        if self._sub is None:
            raise QueueUnavailable("nats_url", "the job queue is not connected")
        try:
            msgs = await self._sub.fetch(1, timeout=timeout_s)
        except nats.js.errors.FetchDisconnectedError:
            await asyncio.sleep(min(timeout_s, 0.5))  # reconnecting: do not spin
            return None
        except nats.errors.TimeoutError:
            return None
        msg = msgs[0]
        try:
            body = json.loads(msg.data)
            record = _record_of_body(body)
        except (ValueError, KeyError, TypeError, InvalidArgument):
            log.error("dropping an unreadable job message (stream sequence %s)", msg.metadata.sequence.stream)
            await msg.term()
            return None
        return await self._bind(msg, record, int(body.get("attempts_before", 0)), worker_id)

    async def _bind(self, msg: Msg, fresh: JobRecord, attempts_before: int, worker_id: str) -> Claim | None:
        """Mark the job running for this delivery, or drop a message that no longer carries a job."""
        seq, delivered = msg.metadata.sequence.stream, msg.metadata.num_delivered
        for _ in range(_CAS_TRIES):
            found = await self._record(fresh.job_id)
            if found is None:
                await self._create_record(fresh)  # it expired, or its submitter is between two steps
                continue
            record, revision = found
            if record.state in FINAL_STATES or record.stream_seq not in (0, seq):
                await msg.ack_sync()  # finished or cancelled, or a stale copy of a job queued again
                return None
            claimed = replace(
                record,
                state="running",
                attempts=attempts_before + delivered,
                worker_id=worker_id,
                started_time_ns=_now_ns(),
                stream_seq=seq,
            )
            new_revision = await self._swap(claimed, revision)
            if new_revision is not None:
                return Claim(claimed, new_revision, msg, record.worker_id)
        return None  # left to its next delivery

    def update(self, claim: Claim, **changes: Any) -> None:
        """Write a running job's record (progress); LeaseLost when another delivery owns the job now."""
        self._run(self._update(claim, replace(claim.record, **changes)))

    async def _update(self, claim: Claim, record: JobRecord) -> None:
        revision = await self._swap(record, claim.revision)
        if revision is None:
            raise LeaseLost(claim.record.job_id)
        claim.record, claim.revision = record, revision

    def heartbeat(self, claim: Claim) -> None:
        """Renew the lease: an in-progress ack resets the consumer's ack wait (none once settled)."""
        self._run(self._heartbeat(claim))

    @staticmethod
    async def _heartbeat(claim: Claim) -> None:
        if not claim.settled:  # runs on the loop thread, as the settling calls do: no race with them
            await claim.msg.in_progress()

    def finish(self, claim: Claim, state: str, **changes: Any) -> JobRecord:
        """Store a final state, then acknowledge the message (which removes it from the stream)."""
        if state not in FINAL_STATES:
            raise ValueError(state)
        final = replace(claim.record, state=state, finished_time_ns=_now_ns(), **changes)
        return self._run(self._finish(claim, final))

    async def _finish(self, claim: Claim, final: JobRecord) -> JobRecord:
        await self._update(claim, final)
        await self._drop_marker(final)
        with contextlib.suppress(nats.js.errors.Error):
            await self.kv.delete(f"cancel.{final.job_id}")
        claim.settled = True
        await claim.msg.ack_sync()
        return final

    def retry(self, claim: Claim, delay_s: float, error_field: str, error_message: str) -> JobRecord:
        """Give the job back for another attempt after `delay_s` (the attempt counts)."""
        record = replace(
            claim.record, state="pending", worker_id="", error_field=error_field, error_message=error_message
        )
        return self._run(self._retry(claim, record, delay_s))

    async def _retry(self, claim: Claim, record: JobRecord, delay_s: float) -> JobRecord:
        await self._update(claim, record)
        claim.settled = True
        await claim.msg.nak(delay=delay_s)
        return record

    def release(self, claim: Claim) -> JobRecord:
        """Give a running job back on shutdown; the interrupted attempt does not count.

        The job is queued again as a new message (a redelivery would count towards `max_deliver`); the
        record names the new message, so the old one is dropped if it is ever delivered again.
        """
        return self._run(self._release(claim))

    async def _release(self, claim: Claim) -> JobRecord:
        record = claim.record
        attempts = max(0, record.attempts - 1)
        ack = await self.js.publish(
            self.config.subject,
            _body(record, attempts),
            headers={"Nats-Msg-Id": f"{record.job_id}.{record.stream_seq}.released"},
        )
        queued = replace(record, state="pending", attempts=attempts, worker_id="", stream_seq=ack.seq)
        await self._update(claim, queued)
        claim.settled = True
        await claim.msg.ack_sync()
        return queued
