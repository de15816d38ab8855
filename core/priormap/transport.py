"""What every service's transports share: gRPC status mapping and channel options, tokens, Zenoh config.

Also the refusal of undecodable request bytes with `INVALID_ARGUMENT` (`RefuseUndecodable`), and TLS:
`add_grpc_port` and `grpc_channel` for gRPC, a Zenoh configuration file (`transport/link/tls`) for Zenoh.
"""

from __future__ import annotations

import hmac
import inspect
import json
import os
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import zenoh
from google.protobuf.message import DecodeError

from priormap.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PriormapError,
    ResourceExhausted,
)

ZENOH_CONFIG_VARIABLE = "ZENOH_CONFIG"  # Zenoh's own: the path of a JSON5 configuration file

GRPC_STATUS: dict[type[PriormapError], grpc.StatusCode] = {
    InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    NotFound: grpc.StatusCode.NOT_FOUND,
    FailedPrecondition: grpc.StatusCode.FAILED_PRECONDITION,
    PermissionDenied: grpc.StatusCode.UNAUTHENTICATED,
    ResourceExhausted: grpc.StatusCode.RESOURCE_EXHAUSTED,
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


def read_pem(path: str, field: str) -> bytes:
    """The bytes of a PEM file named by setting `field`."""
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise InvalidArgument(field, f"cannot read {path} ({exc.strerror})") from exc


def add_grpc_port(
    server: grpc.aio.Server, address: str, cert_file: str = "", key_file: str = "", client_ca_file: str = ""
) -> int:
    """Bind `address`: TLS with a certificate and its key, mutual TLS with a client CA too, else plaintext.

    Returns:
        The bound port (0 when binding failed).

    Raises:
        InvalidArgument: only one of certificate and key, a client CA without them, or an unreadable file.
    """
    if not (cert_file or key_file or client_ca_file):
        return server.add_insecure_port(address)
    if not (cert_file and key_file):
        raise InvalidArgument("grpc_tls_cert_file", "TLS needs both a certificate and its private key")
    credentials = grpc.ssl_server_credentials(
        [(read_pem(key_file, "grpc_tls_key_file"), read_pem(cert_file, "grpc_tls_cert_file"))],
        root_certificates=read_pem(client_ca_file, "grpc_tls_client_ca_file") if client_ca_file else None,
        require_client_auth=bool(client_ca_file),
    )
    return server.add_secure_port(address, credentials)


@dataclass(frozen=True)
class ClientTls:
    """TLS of a client channel (PEM file paths; empty: not used).

    Attributes:
        ca_file: the CA that signed the server's certificate (empty: the system's roots).
        cert_file: the client's certificate, for mutual TLS.
        key_file: its private key.
    """

    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""

    def credentials(self) -> grpc.ChannelCredentials:
        """The channel credentials these files describe."""
        if bool(self.cert_file) != bool(self.key_file):
            raise InvalidArgument("tls_cert_file", "a client certificate needs its private key")
        return grpc.ssl_channel_credentials(
            root_certificates=read_pem(self.ca_file, "tls_ca_file") if self.ca_file else None,
            private_key=read_pem(self.key_file, "tls_key_file") if self.key_file else None,
            certificate_chain=read_pem(self.cert_file, "tls_cert_file") if self.cert_file else None,
        )


def grpc_channel(
    target: str, options: Sequence[tuple[str, Any]], tls: ClientTls | None = None
) -> grpc.Channel:
    """A client channel: TLS when `tls` is given, else plaintext."""
    if tls is None:
        return grpc.insecure_channel(target, options=list(options))
    return grpc.secure_channel(target, tls.credentials(), options=list(options))


def bearer_matches(authorization: str | None, token: str) -> bool:
    """Whether an `authorization` value is `Bearer <token>` (constant-time comparison)."""
    return hmac.compare_digest((authorization or "").encode(), f"Bearer {token}".encode())


def require_bearer(authorization: str | None, token: str, role: str) -> None:
    """The token check of every transport: `authorization` must be `Bearer <token>` when a token is set.

    Raises:
        PermissionDenied: naming the `role` (read, write) of the token that is required.
    """
    if token and not bearer_matches(authorization, token):
        raise PermissionDenied("authorization", f"a valid {role} token is required")


def zenoh_config(
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    multicast_scouting: bool,
    config_file: str = "",
) -> zenoh.Config:
    """A Zenoh configuration from explicit settings, over an optional Zenoh configuration file.

    The file (`config_file`, else Zenoh's own `ZENOH_CONFIG` variable when set) carries what the explicit
    settings do not: TLS certificates (`transport/link/tls`), access control. The explicit mode, scouting
    and endpoints always win over it.
    """
    path = config_file or os.environ.get(ZENOH_CONFIG_VARIABLE, "")
    if path and not os.path.isfile(path):
        raise InvalidArgument("zenoh_config_file", f"{path} is not a file")
    config = zenoh.Config.from_file(path) if path else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


# ------------------------------------------------------------ undecodable requests


class UndecodableRequest:
    """What the request deserializer yields for bytes that do not parse as the method's message."""

    __slots__ = ("detail",)

    def __init__(self, detail: str) -> None:
        self.detail = detail


def _tolerant(deserialize: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """A deserializer that returns `UndecodableRequest` instead of raising on corrupt bytes."""

    def run(data: bytes) -> Any:
        try:
            return deserialize(data)
        except DecodeError as exc:
            return UndecodableRequest(str(exc))

    return run


async def _refuse(context: grpc.aio.ServicerContext[Any, Any], request: UndecodableRequest) -> None:
    await context.abort(
        grpc.StatusCode.INVALID_ARGUMENT, f"request: not a valid protobuf message ({request.detail})"
    )


async def _checked_stream(
    requests: AsyncIterator[Any], context: grpc.aio.ServicerContext[Any, Any]
) -> AsyncIterator[Any]:
    async for request in requests:
        if isinstance(request, UndecodableRequest):
            await _refuse(context, request)
        yield request


async def _responses(result: Any) -> AsyncIterator[Any]:
    """The responses of a streaming handler: an async or plain iterator, or a coroutine that writes them."""
    if hasattr(result, "__aiter__"):
        async for response in result:
            yield response
    elif inspect.isawaitable(result):
        await result
    else:
        for response in result:
            yield response


def _wrap_unary_in(behavior: Callable[..., Any], streams_out: bool) -> Callable[..., Any]:
    if streams_out:

        async def unary_stream(request: Any, context: grpc.aio.ServicerContext[Any, Any]) -> Any:
            if isinstance(request, UndecodableRequest):
                await _refuse(context, request)
            async for response in _responses(behavior(request, context)):
                yield response

        return unary_stream

    async def unary_unary(request: Any, context: grpc.aio.ServicerContext[Any, Any]) -> Any:
        if isinstance(request, UndecodableRequest):
            await _refuse(context, request)
        result = behavior(request, context)
        return await result if inspect.isawaitable(result) else result

    return unary_unary


def _wrap_stream_in(behavior: Callable[..., Any], streams_out: bool) -> Callable[..., Any]:
    if streams_out:

        async def stream_stream(
            requests: AsyncIterator[Any], context: grpc.aio.ServicerContext[Any, Any]
        ) -> Any:
            async for response in _responses(behavior(_checked_stream(requests, context), context)):
                yield response

        return stream_stream

    async def stream_unary(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext[Any, Any]) -> Any:
        result = behavior(_checked_stream(requests, context), context)
        return await result if inspect.isawaitable(result) else result

    return stream_unary


class RefuseUndecodable(grpc.aio.ServerInterceptor):  # type: ignore[type-arg]  # any request type
    """Answers `INVALID_ARGUMENT` to request bytes that are not the method's message.

    Without it, grpc reports a deserialization failure as `UNKNOWN` and logs a traceback. The method's
    deserializer is replaced by one that hands an `UndecodableRequest` to a wrapper of the handler, which
    refuses it before the service's code runs (in a request stream: when that message is read).
    """

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],  # type: ignore[type-arg]
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:  # type: ignore[type-arg]
        """The method's handler with a tolerant deserializer and a refusing wrapper."""
        handler = await continuation(handler_call_details)
        if handler is None or handler.request_deserializer is None:
            return handler
        deserializer = _tolerant(handler.request_deserializer)
        serializer = handler.response_serializer
        if handler.unary_unary is not None:
            return grpc.unary_unary_rpc_method_handler(
                _wrap_unary_in(handler.unary_unary, False), deserializer, serializer
            )
        if handler.unary_stream is not None:
            return grpc.unary_stream_rpc_method_handler(
                _wrap_unary_in(handler.unary_stream, True), deserializer, serializer
            )
        if handler.stream_unary is not None:
            return grpc.stream_unary_rpc_method_handler(
                _wrap_stream_in(handler.stream_unary, False), deserializer, serializer
            )
        if handler.stream_stream is not None:
            return grpc.stream_stream_rpc_method_handler(
                _wrap_stream_in(handler.stream_stream, True), deserializer, serializer
            )
        return handler


# ------------------------------------------------------------------- Zenoh tokens


def zenoh_token_attachment(token: str) -> bytes | None:
    """The attachment a Zenoh put or query carries to prove `token` (None when no token is set)."""
    return f"Bearer {token}".encode() if token else None


def zenoh_authorized(attachment: zenoh.ZBytes | None, token: str) -> bool:
    """Whether a sample's or query's attachment is `Bearer <token>` (always true when no token is set)."""
    if not token:
        return True
    given = attachment.to_bytes() if attachment is not None else b""
    return hmac.compare_digest(given, f"Bearer {token}".encode())
