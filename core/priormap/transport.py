"""What every service's transports share: gRPC status mapping and channel options, tokens, Zenoh config."""

from __future__ import annotations

import hmac
import json
from collections.abc import Sequence
from typing import Any

import grpc
import zenoh

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, PermissionDenied, PriormapError

GRPC_STATUS: dict[type[PriormapError], grpc.StatusCode] = {
    InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    NotFound: grpc.StatusCode.NOT_FOUND,
    FailedPrecondition: grpc.StatusCode.FAILED_PRECONDITION,
    PermissionDenied: grpc.StatusCode.UNAUTHENTICATED,
}


def grpc_status(exc: PriormapError) -> grpc.StatusCode:
    """The gRPC status of a priormap error (INTERNAL for an unknown kind)."""
    return next(
        (code for kind, code in GRPC_STATUS.items() if isinstance(exc, kind)), grpc.StatusCode.INTERNAL
    )


def grpc_server_options(max_message_bytes: int) -> list[tuple[str, Any]]:
    """Server channel arguments: explicit message limits and keepalive suited to vehicle links."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
        ("grpc.keepalive_permit_without_calls", 1),
    ]


def bearer_matches(authorization: str | None, token: str) -> bool:
    """Whether an `authorization` value is `Bearer <token>` (constant-time comparison)."""
    return hmac.compare_digest((authorization or "").encode(), f"Bearer {token}".encode())


def zenoh_config(
    mode: str, connect: Sequence[str], listen: Sequence[str], multicast_scouting: bool
) -> zenoh.Config:
    """A Zenoh configuration from explicit settings (no config file needed)."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config
