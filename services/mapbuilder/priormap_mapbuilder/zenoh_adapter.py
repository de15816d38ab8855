"""Zenoh transport of the map builder: job submissions in, job events out, over one session.

Submissions: a JSON `put` on `priormap/v1/mapbuilder/jobs/submit` with `log_dir`, optional `options` and
`request_id`. Events: JSON on `priormap/v1/mapbuilder/jobs/events/<job_id>` with `kind` (submitted,
started, progress, succeeded, failed, cancelled, released, rejected), the job's state and progress, the
worker id and, for `rejected` (a bad submission), the `request_id` and the error. Callbacks only decode
and hand the work to a queue that a worker thread drains (Zenoh callbacks must not block).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from typing import Any

import zenoh

from priormap import keys
from priormap.errors import PriormapError
from priormap.transport import zenoh_config
from priormap_mapbuilder.jobs import JobRecord
from priormap_mapbuilder.worker import MapBuilderService

log = logging.getLogger(__name__)
JOB_EVENTS_ALL = f"{keys.JOB_EVENTS}/**"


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
    """Subscribes to submissions and publishes job events."""

    def __init__(self, service: MapBuilderService) -> None:
        self.service = service
        self._session: zenoh.Session | None = None
        self._subscriber: Any = None
        self._inbox: queue.Queue[bytes | None] = queue.Queue()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Open the session, subscribe, and start the submission thread."""
        s = self.service.settings
        self._session = zenoh.open(
            zenoh_config(s.zenoh_mode, s.zenoh_connect, s.zenoh_listen, s.zenoh_multicast_scouting)
        )
        self._subscriber = self._session.declare_subscriber(
            keys.JOB_SUBMIT, lambda sample: self._inbox.put(sample.payload.to_bytes())
        )
        self.service.add_listener(self.publish)
        self._thread = threading.Thread(target=self._drain, name="zenoh-submit", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread, undeclare and close the session."""
        self._inbox.put(None)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._subscriber is not None:
            self._subscriber.undeclare()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh's stub leaves close untyped
            self._session = None

    def publish(self, kind: str, record: JobRecord, extra: dict[str, Any]) -> None:
        """Put one job event."""
        if self._session is not None:
            self._session.put(job_event_key(record.job_id), json.dumps(event_payload(kind, record, extra)))

    def _drain(self) -> None:
        while True:
            payload = self._inbox.get()
            if payload is None:
                return
            self._submit(payload)

    def _submit(self, payload: bytes) -> None:
        request_id = ""
        try:
            body = json.loads(payload)
            if not isinstance(body, dict):
                raise PriormapError("payload", "expected a JSON object")
            request_id = str(body.get("request_id", ""))
            options = body.get("options", {})
            if not isinstance(options, dict):
                raise PriormapError("options", "expected a JSON object")
            record = self.service.submit(str(body.get("log_dir", "")), options)
            if self._session is not None:
                self._session.put(
                    job_event_key(record.job_id),
                    json.dumps(event_payload("accepted", record, {"request_id": request_id})),
                )
        except (PriormapError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            field, message = (
                (exc.field, exc.message) if isinstance(exc, PriormapError) else ("payload", str(exc))
            )
            log.warning("rejected Zenoh submission %s: %s: %s", request_id, field, message)
            if self._session is not None:
                self._session.put(
                    f"{keys.JOB_EVENTS}/rejected",
                    json.dumps(
                        {
                            "kind": "rejected",
                            "request_id": request_id,
                            "error": {"field": field, "message": message},
                        }
                    ),
                )
