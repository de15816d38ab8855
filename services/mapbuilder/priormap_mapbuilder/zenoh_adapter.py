"""Zenoh transport of the map builder: job submissions in, job events out, over one session.

Submissions: a JSON `put` on `priormap/v1/mapbuilder/jobs/submit` with `log_dir`, optional `options` and
`request_id`, carrying the attachment `Bearer <submit token>` when the worker has a submit token. Events:
JSON on `priormap/v1/mapbuilder/jobs/events/<job_id>` with `kind` (submitted, started, progress,
succeeded, failed, cancelled, released, rejected), the job's state and progress, the worker id and, for
`rejected` (a refused submission), the `request_id`, the gRPC code name and the error. Callbacks only
check the token and the size and hand the work to a bounded queue that a worker thread drains (Zenoh
callbacks must not block). Events leave through a second bounded queue and their own thread, which puts
with congestion control `BLOCK`: Zenoh's default (`DROP`) loses a message whenever the link's batch queue
stays full for a millisecond, which a loaded machine reaches, and a lost `rejected` or `accepted` event
is an answer the submitter never gets. A peer that stops reading stalls only that thread; its queue then
fills and further events are dropped and logged, while submissions and jobs go on.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from priormap import keys
from priormap.errors import InvalidArgument, PermissionDenied, PriormapError, ResourceExhausted
from priormap.transport import grpc_status, zenoh_authorized, zenoh_config
from priormap_mapbuilder.jobs import JobRecord
from priormap_mapbuilder.worker import MapBuilderService

log = logging.getLogger(__name__)
JOB_EVENTS_ALL = f"{keys.JOB_EVENTS}/**"
SUBMISSION_KEYS = frozenset({"log_dir", "options", "request_id"})
MAX_REQUEST_ID_CHARS = 128
EVENT_QUEUE_SIZE = 1024


def job_event_key(job_id: str) -> str:
    """Key of one job's events."""
    return f"{keys.JOB_EVENTS}/{job_id}"


def event_payload(kind: str, record: JobRecord, extra: dict[str, Any]) -> dict[str, Any]:
    """JSON body of one job event."""
    body: dict[str, Any] = {
        "kind": kind,
        "job_id": record.job_id,
        "state": record.state,
        "log_dir": record.log_dir,
        "worker_id": record.worker_id,
        "attempts": record.attempts,
    }
    if record.error_field:
        body["error"] = {"field": record.error_field, "message": record.error_message}
    if record.result:
        body["result"] = record.result
    body.update(extra)
    return body


class ZenohAdapter:
    """Subscribes to submissions and publishes job events.

    A submission must carry the submit token (when one is set) as its attachment, `Bearer <token>`. Every
    refused submission gets a `rejected` event with the gRPC code name and the field; the submission
    thread outlives any one message (`alive` says whether it runs, and health follows it).
    """

    def __init__(self, service: MapBuilderService) -> None:
        self.service = service
        self._session: zenoh.Session | None = None
        self._subscriber: Any = None
        settings = service.settings
        self._token = settings.submit_token.get_secret_value()
        self._max_bytes = settings.zenoh_max_submission_bytes
        self._inbox: queue.Queue[_Submission | None] = queue.Queue(maxsize=settings.zenoh_inbox_size)
        self._outbox: queue.Queue[_Event | None] = queue.Queue(maxsize=EVENT_QUEUE_SIZE)
        self._thread: threading.Thread | None = None
        self._sender: threading.Thread | None = None
        self.events_dropped = 0

    @property
    def alive(self) -> bool:
        """Whether the submission and event threads are running."""
        threads = (self._thread, self._sender)
        return all(t is not None and t.is_alive() for t in threads)

    def start(self) -> None:
        """Open the session, subscribe, and start the submission thread."""
        s = self.service.settings
        self._session = zenoh.open(
            zenoh_config(
                s.zenoh_mode, s.zenoh_connect, s.zenoh_listen, s.zenoh_multicast_scouting, s.zenoh_config_file
            )
        )
        self._subscriber = self._session.declare_subscriber(keys.JOB_SUBMIT, self._on_sample)
        self.service.add_listener(self.publish)
        self._sender = threading.Thread(target=self._send, name="zenoh-events", daemon=True)
        self._sender.start()
        self._thread = threading.Thread(target=self._drain, name="zenoh-submit", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the threads (queued events are sent first), undeclare and close the session."""
        _stop(self._inbox, self._thread)
        _stop(self._outbox, self._sender)
        if self._subscriber is not None:
            self._subscriber.undeclare()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh's stub leaves close untyped
            self._session = None

    def publish(self, kind: str, record: JobRecord, extra: dict[str, Any]) -> None:
        """Queue one job event (never blocks)."""
        self._emit(job_event_key(record.job_id), event_payload(kind, record, extra))

    def _emit(self, key: str, body: dict[str, Any]) -> None:
        try:
            self._outbox.put_nowait(_Event(key, json.dumps(body)))
        except queue.Full:
            self.events_dropped += 1
            log.warning("Zenoh event queue full: dropped %s (%d dropped)", key, self.events_dropped)

    def _send(self) -> None:
        while True:
            event = self._outbox.get()
            if event is None or self._session is None:
                return
            try:
                self._session.put(event.key, event.body, congestion_control=zenoh.CongestionControl.BLOCK)
            except Exception:  # a closed session or a bad key must not end the loop
                log.exception("Zenoh event put failed")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: check the size and the token, queue the rest (never blocks)."""
        if len(sample.payload) > self._max_bytes:
            self._reject("", InvalidArgument("payload", f"more than {self._max_bytes} bytes"))
            return
        payload = sample.payload.to_bytes()
        if not zenoh_authorized(sample.attachment, self._token):
            denied = PermissionDenied("authorization", "a valid submit token is required (attachment)")
            self._reject(_request_id(payload), denied)
            return
        try:
            self._inbox.put_nowait(_Submission(payload))
        except queue.Full:
            full = ResourceExhausted("queue", "too many submissions waiting; retry later")
            self._reject(_request_id(payload), full)

    def _drain(self) -> None:
        while True:
            submission = self._inbox.get()
            if submission is None:
                return
            try:
                self._submit(submission.payload)
            except Exception as exc:  # a bug must not end the loop: report it, keep taking submissions
                log.exception("Zenoh submission failed")
                self._reject("", PriormapError("internal", f"{type(exc).__name__}: {exc}"))

    def _submit(self, payload: bytes) -> None:
        request_id = ""
        try:
            body = json.loads(payload)
            if not isinstance(body, dict):
                raise InvalidArgument("payload", "expected a JSON object")
            request_id = str(body.get("request_id", ""))[:MAX_REQUEST_ID_CHARS]
            log_dir, options = _parse_submission(body)
            record = self.service.submit(log_dir, options)
            self._emit(
                job_event_key(record.job_id), event_payload("accepted", record, {"request_id": request_id})
            )
        except PriormapError as exc:
            self._reject(request_id, exc)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            self._reject(request_id, InvalidArgument("payload", str(exc)))

    def _reject(self, request_id: str, exc: PriormapError) -> None:
        """Publish a `rejected` event (the code is the gRPC status name the same error gets over gRPC)."""
        log.warning("rejected Zenoh submission %r: %s", request_id, exc)
        error = {"field": exc.field, "message": exc.message}
        body = {"kind": "rejected", "request_id": request_id, "code": grpc_status(exc).name, "error": error}
        self._emit(f"{keys.JOB_EVENTS}/rejected", body)


@dataclass(frozen=True)
class _Submission:
    payload: bytes


@dataclass(frozen=True)
class _Event:
    key: str
    body: str


def _stop(box: queue.Queue[Any], thread: threading.Thread | None) -> None:
    """End a queue's thread after what is queued, waiting at most a few seconds."""
    with contextlib.suppress(queue.Full):
        box.put(None, timeout=5.0)
    if thread is not None:
        thread.join(timeout=5.0)


def _request_id(payload: bytes) -> str:
    """The `request_id` of a submission, for its events ("" when there is none to read)."""
    try:
        body = json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return ""
    return str(body.get("request_id", ""))[:MAX_REQUEST_ID_CHARS] if isinstance(body, dict) else ""


def _parse_submission(body: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """`log_dir` and `options` of a submission; unknown keys and wrong types are refused by name."""
    unknown = sorted(set(body) - SUBMISSION_KEYS)
    if unknown:
        raise InvalidArgument(unknown[0], f"unknown key (known: {', '.join(sorted(SUBMISSION_KEYS))})")
    log_dir = body.get("log_dir", "")
    if not isinstance(log_dir, str):
        raise InvalidArgument("log_dir", "expected a string")
    options = body.get("options", {})
    if not isinstance(options, dict):
        raise InvalidArgument("options", "expected a JSON object")
    return log_dir, options
