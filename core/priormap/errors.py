"""Error types that every transport maps to its own status (gRPC code, HTTP status, CLI exit code 2).

Each error names the offending field so that a caller can fix the request without reading logs.
"""

from __future__ import annotations


class PriormapError(Exception):
    """Base class of errors a caller can act on."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class InvalidArgument(PriormapError, ValueError):
    """The request is malformed: wrong shape, dtype, value range, or not a rotation."""


class NotFound(PriormapError, KeyError):
    """The request names something that does not exist (a traversal, a city, a session)."""

    def __str__(self) -> str:  # KeyError would otherwise quote the message
        return f"{self.field}: {self.message}"


class FailedPrecondition(PriormapError):
    """The request is well formed but the system is not in a state to accept it (e.g. incomplete layer)."""


class PermissionDenied(PriormapError):
    """The request lacks the token that the operation requires."""


class ResourceExhausted(PriormapError):
    """The request is well formed but over a limit of the moment (concurrent uploads, streams, a queue)."""
