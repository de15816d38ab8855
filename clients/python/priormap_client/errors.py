"""Errors of the client SDK beyond the shared priormap errors."""

from __future__ import annotations

from priormap.errors import PriormapError


class ServiceUnavailable(PriormapError):
    """The service could not be reached or failed internally (the field is the gRPC status name)."""
