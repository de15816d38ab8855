"""The NATS side of the job queue: connection options, the stream, consumer and bucket, the loop thread.

The options cover authentication, TLS and reconnects; the queue's blocking API runs on the loop thread.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import ssl
import threading
from collections.abc import Coroutine
from typing import Any, TypeVar

import nats.js.errors
from nats.js import JetStreamContext, api
from nats.js.kv import KeyValue

from priormap.errors import InvalidArgument
from priormap_mapbuilder.jobs import QueueConfig, QueueUnavailable

log = logging.getLogger("priormap.mapbuilder.jobs")
T = TypeVar("T")


class LoopThread:
    """An asyncio loop in a daemon thread: the NATS connection lives there and callers block on it."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="nats-queue", daemon=True)
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float) -> T:
        """Run a coroutine on the loop and wait for its result; QueueUnavailable after `timeout_s`."""
        future = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return future.result(timeout_s)
        except concurrent.futures.TimeoutError as exc:
            future.cancel()
            raise QueueUnavailable("nats_url", f"no answer from NATS in {timeout_s:.0f} s") from exc

    def close(self) -> None:
        """Stop the loop and its thread."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.loop.close()


def connect_options(c: QueueConfig) -> dict[str, Any]:
    """The arguments of `nats.connect` for the queue's servers, authentication and TLS."""
    options: dict[str, Any] = {
        "servers": list(c.servers),
        "name": "priormap-mapbuilder",
        "connect_timeout": min(c.op_timeout_s, c.connect_timeout_s),
        "max_reconnect_attempts": -1,  # a server restart or failover: keep trying
        "reconnect_time_wait": 0.5,
        "error_cb": _on_error,
        "disconnected_cb": _on_disconnected,
        "reconnected_cb": _on_reconnected,
    }
    if c.token:
        options["token"] = c.token
    if c.creds_file:
        options["user_credentials"] = c.creds_file
    tls = _tls_context(c)
    if tls is not None:
        options["tls"] = tls
    return options


async def ensure_stream(js: JetStreamContext, c: QueueConfig) -> None:
    """Create the stream of submissions, or update an existing one to `c`."""
    config = api.StreamConfig(
        name=c.stream,
        subjects=[c.subject],
        retention=api.RetentionPolicy.WORK_QUEUE,
        storage=api.StorageType.FILE,
        num_replicas=c.replicas,
        duplicate_window=c.duplicate_window_s,
    )
    try:
        await js.add_stream(config)
    except nats.js.errors.BadRequestError as exc:
        if exc.err_code != 10058:  # the stream exists with another configuration: update it
            raise
        await js.update_stream(config)


async def ensure_consumer(js: JetStreamContext, c: QueueConfig) -> None:
    """Create the durable consumer every worker pulls from, or update its ack wait and max_deliver."""
    await js.add_consumer(  # creates it, or updates ack wait and max_deliver of the existing one
        c.stream,
        api.ConsumerConfig(
            durable_name=c.consumer,
            ack_policy=api.AckPolicy.EXPLICIT,
            ack_wait=c.lease_timeout_s,
            max_deliver=c.max_attempts + 1,
            filter_subject=c.subject,
            deliver_policy=api.DeliverPolicy.ALL,
        ),
    )


async def ensure_bucket(js: JetStreamContext, c: QueueConfig) -> KeyValue:
    """The KV bucket of job records, created if absent."""
    config = api.KeyValueConfig(
        bucket=c.bucket,
        history=1,
        storage=api.StorageType.FILE,
        replicas=c.replicas,
        ttl=c.record_ttl_s or None,
    )
    try:
        return await js.create_key_value(config)
    except nats.js.errors.BadRequestError as exc:
        if exc.err_code != 10058:
            raise
        return await js.key_value(c.bucket)  # exists with other limits: use it as it is


def _tls_context(config: QueueConfig) -> ssl.SSLContext | None:
    """The client TLS context: with a CA file, a client certificate or a `tls://` URL."""
    wanted = config.tls_ca_file or config.tls_cert_file or any(s.startswith("tls://") for s in config.servers)
    if not wanted:
        return None
    try:
        context = ssl.create_default_context(cafile=config.tls_ca_file or None)
        if config.tls_cert_file:
            context.load_cert_chain(config.tls_cert_file, config.tls_key_file or None)
    except (OSError, ssl.SSLError) as exc:
        raise InvalidArgument("nats_tls_ca_file", f"cannot load the NATS TLS files: {exc}") from exc
    return context


async def _on_error(exc: Exception) -> None:
    log.warning("NATS: %s: %s", type(exc).__name__, exc)


async def _on_disconnected() -> None:
    log.warning("NATS: disconnected; reconnecting")


async def _on_reconnected() -> None:
    log.info("NATS: reconnected")
