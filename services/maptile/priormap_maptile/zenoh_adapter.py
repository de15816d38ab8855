"""Zenoh transport of the map-tile service: `tile updated` events and a patch queryable.

One Zenoh session per process. Events are published from the service's commit/delete listener;
queries are received on a channel and answered by a worker thread (Zenoh callbacks must not block).
Events from other replicas sharing the store trigger a catalog refresh here.
"""

from __future__ import annotations

import json
import logging
import threading
import uuid
from typing import Any

import zenoh

from priormap import keys, wire
from priormap.errors import PriormapError
from priormap.transport import zenoh_config
from priormap.v1 import maptile_pb2
from priormap_maptile.service import MapTileService, TileEvent
from priormap_maptile.settings import MapTileSettings

log = logging.getLogger(__name__)


def event_payload(event: TileEvent, origin: str) -> dict[str, Any]:
    """JSON body of one tile's `tile updated` event."""
    return {
        "kind": event.kind,
        "city": event.city,
        "traversal_id": event.traversal_id,
        "time_ns": event.time_ns,
        "origin": origin,
    }


class ZenohAdapter:
    """Publishes tile events and answers patch queries over one Zenoh session."""

    def __init__(self, service: MapTileService, settings: MapTileSettings) -> None:
        self.service = service
        self.settings = settings
        self.origin = uuid.uuid4().hex
        self._session: zenoh.Session | None = None
        self._queryable: Any = None
        self._subscriber: Any = None
        self._worker: threading.Thread | None = None

    def start(self) -> None:
        """Open the session, declare the queryable and subscribe to other replicas' events."""
        s = self.settings
        self._session = zenoh.open(
            zenoh_config(s.zenoh_mode, s.zenoh_connect, s.zenoh_listen, s.zenoh_multicast_scouting)
        )
        self._queryable = self._session.declare_queryable(keys.PATCH_QUERYABLE)
        self._subscriber = self._session.declare_subscriber(keys.TILE_EVENTS_ALL, self._on_event)
        self.service.add_listener(self.publish)
        self._worker = threading.Thread(target=self._serve_queries, name="zenoh-patch", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Undeclare everything and close the session."""
        if self._queryable is not None:
            self._queryable.undeclare()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        if self._subscriber is not None:
            self._subscriber.undeclare()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh ships no annotation for close
        self._session = None

    def publish(self, event: TileEvent) -> None:
        """One `tile updated` message per changed tile."""
        if self._session is None:
            return
        payload = event_payload(event, self.origin)
        for tile in event.tiles:
            body = dict(payload, tx=tile.tx, ty=tile.ty, version=event.versions.get(tile, ""))
            self._session.put(keys.tile_event_key(tile), json.dumps(body).encode())

    def _on_event(self, sample: Any) -> None:
        # Thin callback: a commit by another replica of the same store means our catalog is stale.
        try:
            body = json.loads(sample.payload.to_bytes())
        except (ValueError, AttributeError):
            return
        if body.get("origin") != self.origin:
            threading.Thread(target=self.service.refresh, name="zenoh-refresh", daemon=True).start()

    def _serve_queries(self) -> None:
        for query in self._queryable:
            with query:
                self._answer(query)

    def _answer(self, query: Any) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = wire.parse_message(maptile_pb2.PatchRequest, payload)
            patch_query = wire.query_from_proto(
                request,
                default_window_s=self.settings.exclude_window_s,
                max_range_m=self.settings.max_range_m,
            )
            patch = self.service.get_patch(patch_query)
            query.reply(keys.PATCH_QUERYABLE, wire.patch_to_blob(patch))
        except PriormapError as exc:
            query.reply_err(
                json.dumps({"error": type(exc).__name__, "field": exc.field, "message": exc.message}).encode()
            )
        except Exception as exc:  # the worker must survive any one bad query
            log.exception("zenoh patch query failed")
            query.reply_err(json.dumps({"error": "Internal", "field": "", "message": str(exc)}).encode())
