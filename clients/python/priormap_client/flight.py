"""Patches over Arrow Flight, the map-tile service's bulk path beside gRPC (needs pyarrow).

The service serves it when started with `--flight-port` (`PRIORMAP_MAPTILE_FLIGHT_ENABLED`). A patch is
the one gRPC `GetPatch` returns for the same query, point for point; only the transport differs.
"""

from __future__ import annotations

import json

from pyarrow import flight

from priormap import arrow_patch, wire
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, PermissionDenied, PriormapError
from priormap.retrieval import Patch, PatchQuery
from priormap.transport import ClientTls, read_pem
from priormap_client.errors import ServiceUnavailable

_KINDS: dict[str, type[PriormapError]] = {
    kind.__name__: kind for kind in (InvalidArgument, NotFound, FailedPrecondition, PermissionDenied)
}

# Flight's error classes by the gRPC status name the gRPC client reports for the same failure
_STATUS: tuple[tuple[type[flight.FlightError], str], ...] = (
    (flight.FlightTimedOutError, "DEADLINE_EXCEEDED"),
    (flight.FlightUnavailableError, "UNAVAILABLE"),
    (flight.FlightCancelledError, "CANCELLED"),
    (flight.FlightInternalError, "INTERNAL"),
)


def translate_flight(error: flight.FlightError) -> PriormapError:
    """The priormap error a Flight error carries; ServiceUnavailable for any other failure."""
    try:
        info = json.loads(error.extra_info or b"{}")
    except ValueError:
        info = {}
    kind = _KINDS.get(str(info.get("kind", "")))
    if kind is not None:
        return kind(str(info.get("field", "")), str(info.get("message", "")))
    detail = str(error).split(". Detail:")[0]
    if isinstance(error, flight.FlightUnauthenticatedError | flight.FlightUnauthorizedError):
        return PermissionDenied("authorization", detail)
    status = next((name for cls, name in _STATUS if isinstance(error, cls)), "UNKNOWN")
    return ServiceUnavailable(status, detail)


class FlightPatchClient:
    """Typed Arrow Flight client of patches, with the gRPC client's token and deadline conventions."""

    def __init__(
        self, location: str, *, token: str = "", timeout_s: float = 30.0, tls: ClientTls | None = None
    ) -> None:
        """Connect to `location` (`grpc+tcp://host:port`, or `grpc+tls://` with `tls`)."""
        self.location = location
        self.timeout_s = timeout_s
        self._headers = [(b"authorization", f"Bearer {token}".encode())] if token else []
        options = {}
        if tls is not None:
            if bool(tls.cert_file) != bool(tls.key_file):
                raise InvalidArgument("tls_cert_file", "a client certificate needs its private key")
            if tls.ca_file:
                options["tls_root_certs"] = read_pem(tls.ca_file, "tls_ca_file")
            if tls.cert_file:
                options["cert_chain"] = read_pem(tls.cert_file, "tls_cert_file")
                options["private_key"] = read_pem(tls.key_file, "tls_key_file")
        self._client = flight.FlightClient(location, **options)

    def close(self) -> None:
        """Close the connection."""
        self._client.close()

    def __enter__(self) -> FlightPatchClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def get_patch(self, query: PatchQuery, timeout_s: float | None = None) -> Patch:
        """The patch of `query`, its columns copied once from the received batches into place."""
        options = flight.FlightCallOptions(
            headers=self._headers, timeout=self.timeout_s if timeout_s is None else timeout_s
        )
        ticket = flight.Ticket(wire.query_to_proto(query).SerializeToString())
        try:
            reader = self._client.do_get(ticket, options)
            return arrow_patch.patch_from_batches(reader.schema, (chunk.data for chunk in reader))
        except flight.FlightError as exc:
            raise translate_flight(exc) from exc
