"""Map-builder jobs: their states, records and claims, the queue's settings and errors.

The queue itself, on NATS JetStream, is `nats_queue.py`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import uuid
from dataclasses import dataclass, field
from typing import Any

from nats.aio.msg import Msg

from priormap.errors import InvalidArgument, PriormapError

STATES = ("pending", "running", "succeeded", "failed", "cancelled")
FINAL_STATES = ("succeeded", "failed", "cancelled")


class QueueUnavailable(PriormapError):
    """The NATS servers of the job queue cannot be reached (gRPC `UNAVAILABLE`)."""


class LeaseLost(Exception):
    """The job was delivered to another worker (this worker's lease expired) or its record is gone."""


@dataclass(frozen=True)
class JobRecord:
    """One job as stored in the KV bucket."""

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
    stream_seq: int = 0  # the stream message that carries the job (0: not known yet)

    def to_json(self) -> dict[str, Any]:
        """Stored form."""
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> JobRecord:
        """Inverse of `to_json` (keys of a newer version are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def encode(self) -> bytes:
        """The KV value."""
        return json.dumps(self.to_json()).encode()


@dataclass
class Claim:
    """A delivered job held by one worker: its record, the record's KV revision and the message.

    Settle it (`finish`, `retry`, `release`) through the queue that claimed it: the message belongs to
    that queue's connection.
    """

    record: JobRecord
    revision: int
    msg: Msg
    previous_worker: str = ""  # the worker of the delivery before this one (lost, or it gave the job back)
    settled: bool = False  # acknowledged, or given back: no more in-progress acks


@dataclass(frozen=True)
class QueueConfig:
    """Where the queue lives and how it behaves (from the worker's settings).

    Attributes:
        servers: NATS server URLs (`nats://` or `tls://`).
        stream: JetStream stream of submissions (work-queue retention).
        consumer: durable pull consumer shared by every worker.
        bucket: KV bucket of job records.
        replicas: copies of the stream and the bucket (3 on a 3-node cluster).
        lease_timeout_s: the consumer's ack wait.
        max_attempts: runs of one job before it fails (the consumer's max_deliver is one more).
        duplicate_window_s: the stream's message-id de-duplication window.
        record_ttl_s: job records untouched this long expire (0: never).
        token: NATS authentication token ("" for none).
        creds_file: NATS credentials file (JWT and NKey seed; "" for none).
        tls_ca_file: PEM CA of the servers' certificates ("" for the system roots when TLS is used).
        tls_cert_file: PEM client certificate for mutual TLS.
        tls_key_file: PEM key of `tls_cert_file`.
        connect_timeout_s: how long the first connection may take.
        op_timeout_s: time limit of one queue operation.
    """

    servers: tuple[str, ...] = ("nats://127.0.0.1:4222",)
    stream: str = "PRIORMAP_MAPBUILDER_JOBS"
    consumer: str = "builders"
    bucket: str = "priormap_mapbuilder_jobs"
    replicas: int = 1
    lease_timeout_s: float = 30.0
    max_attempts: int = 3
    duplicate_window_s: float = 120.0
    record_ttl_s: float = 0.0
    token: str = ""
    creds_file: str = ""
    tls_ca_file: str = ""
    tls_cert_file: str = ""
    tls_key_file: str = ""
    connect_timeout_s: float = 30.0
    op_timeout_s: float = 10.0

    @property
    def subject(self) -> str:
        """The one subject of the stream."""
        return f"{self.stream.lower()}.submit"


def dedupe_key(log_dir: str, options: dict[str, Any]) -> str:
    """The key that makes submissions of one drive with the same options one job."""
    return hashlib.sha256(json.dumps([log_dir, options], sort_keys=True).encode()).hexdigest()[:32]


def check_job_id(job_id: str) -> str:
    """A job id (32 hex digits), or InvalidArgument."""
    try:
        if uuid.UUID(hex=job_id).hex != job_id:
            raise ValueError(job_id)
    except (ValueError, TypeError, AttributeError) as exc:
        raise InvalidArgument("job_id", f"{job_id!r} is not a job id") from exc
    return job_id
