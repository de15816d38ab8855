"""`tile updated` events on Zenoh: their signature, and how a subscriber accepts one.

An event says that a tile changed; a subscriber drops what it caches of the tile (a vehicle, the
perception service) or reloads its catalog (another map-tile replica). Where an event key is set,
the map-tile service signs each event with HMAC-SHA256 over its key expression and payload and puts
the signature in the sample's attachment; a subscriber with the same key drops events without a
valid signature. The key itself never travels, so a subscriber that reads events cannot learn it.
A replayed genuine event can only cause another refresh of a tile that did change once.
"""

from __future__ import annotations

import hashlib
import hmac
import json

from priormap import keys
from priormap.mapformat import TileKey

SIGNATURE_SCHEME = b"HMAC-SHA256 "


def event_signature(key_expr: str, payload: bytes, token: str) -> bytes:
    """The attachment that signs an event published on `key_expr` with `payload`."""
    digest = hmac.new(token.encode(), key_expr.encode() + b"\n" + payload, hashlib.sha256).hexdigest()
    return SIGNATURE_SCHEME + digest.encode()


def signature_matches(key_expr: str, payload: bytes, attachment: bytes | None, token: str) -> bool:
    """Whether `attachment` signs the event (always true when no token is set)."""
    if not token:
        return True
    return hmac.compare_digest(attachment or b"", event_signature(key_expr, payload, token))


def accept_tile_event(key_expr: str, payload: bytes, attachment: bytes | None, token: str) -> TileKey | None:
    """The tile of a well-formed, correctly signed event; None for anything else.

    Args:
        key_expr: the sample's key expression (`keys.tile_event_key`).
        payload: the sample's payload (a JSON object).
        attachment: the sample's attachment bytes, or None.
        token: the event key; empty accepts unsigned events.
    """
    if not signature_matches(key_expr, payload, attachment, token):
        return None
    try:
        tile = keys.parse_tile_event_key(key_expr)
        body = json.loads(payload)
    except ValueError:
        return None
    return tile if isinstance(body, dict) else None
