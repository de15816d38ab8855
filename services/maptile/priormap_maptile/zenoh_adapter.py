"""Zenoh transport of the map-tile service: `tile updated` and `tile changed` events, a patch queryable.

One Zenoh session per process. Events are published from the service's commit/delete listener: a
`tile updated` event per tile whose version moved (`keys.TILE_EVENTS`), then a `tile changed` event
per tile the commit's map changes name and per earlier change its verdicts judge (`keys.CHANGE_EVENTS`;
kinds `changed`, `confirmed`, `refuted`); queries are received on a channel and answered by a worker
thread (Zenoh callbacks must not block).
Events from other replicas sharing the store trigger a catalog refresh here, coalesced so that a
flood costs one reload per `event_refresh_interval_s`.

Tokens, as on gRPC and REST: a patch query carries `Bearer <read token>` in its attachment when a
read token is set; events carry an HMAC signature (`priormap.tile_events`) when an event token is
set, and events without a valid one are dropped.
"""

from __future__ import annotations

import json
import logging
import threading
import uuid
from collections.abc import Callable
from typing import Any

import zenoh

from priormap import keys, wire
from priormap.changes import ChangeVerdict, TileChange, kind_names
from priormap.errors import PermissionDenied, PriormapError
from priormap.tile_events import accept_tile_event, event_signature
from priormap.transport import zenoh_authorized, zenoh_config
from priormap.v1 import maptile_pb2
from priormap_maptile.metrics import Metrics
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


def change_payload(event: TileEvent, change: TileChange, origin: str) -> dict[str, Any]:
    """JSON body of one tile's `tile changed` event."""
    observed = event.changes.observed_time_ns if event.changes is not None else 0
    return {
        "kind": "changed",
        "city": event.city,
        "tx": change.tile.tx,
        "ty": change.tile.ty,
        "traversal_id": event.traversal_id,
        "observed_time_ns": observed,
        "score": change.score,
        "changed_area_m2": change.changed_area_m2,
        "kinds": kind_names(change.kind_mask),
        "contradicted_voxels": len(change.contradicted_voxels),
        "version": event.versions.get(change.tile, ""),
        "time_ns": event.time_ns,
        "origin": origin,
    }


def verdict_payload(event: TileEvent, verdict: ChangeVerdict, origin: str) -> dict[str, Any]:
    """JSON body of one `tile changed` event that says a drive confirmed or refuted an earlier change."""
    observed = event.changes.observed_time_ns if event.changes is not None else 0
    return {
        "kind": "confirmed" if len(verdict.confirmed) else "refuted",
        "city": event.city,
        "tx": verdict.tile.tx,
        "ty": verdict.tile.ty,
        "traversal_id": verdict.traversal_id,
        "judged_by": event.traversal_id,
        "observed_time_ns": observed,
        "confirmed_cells": len(verdict.confirmed),
        "refuted_cells": len(verdict.refuted),
        "version": event.versions.get(verdict.tile, ""),
        "time_ns": event.time_ns,
        "origin": origin,
    }


class CoalescedReload:
    """Reloads the catalog in one thread when asked, at most once per `min_interval_s`.

    Requests made while a reload runs or waits fold into the next one: a flood of events costs a
    reload per interval at most, never a thread per event.
    """

    def __init__(
        self, reload: Callable[[], object], min_interval_s: float, on_reload: Callable[[], None]
    ) -> None:
        self._reload = reload
        self._min_interval_s = min_interval_s
        self._on_reload = on_reload
        self._wanted = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="zenoh-reload", daemon=True)
        self._thread.start()

    def request(self) -> None:
        """Ask for a reload (cheap; callable from Zenoh callbacks)."""
        self._wanted.set()

    def close(self) -> None:
        """Stop the thread (a reload in progress finishes first)."""
        self._closed.set()
        self._wanted.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            if self._closed.is_set():
                return
            self._wanted.clear()
            try:
                self._reload()
            except Exception:  # the periodic refresh retries; this thread must go on
                log.exception("catalog reload after a tile event failed")
            self._on_reload()
            if self._closed.wait(self._min_interval_s):
                return


class ZenohAdapter:
    """Publishes tile events and answers patch queries over one Zenoh session."""

    def __init__(self, service: MapTileService, settings: MapTileSettings, metrics: Metrics) -> None:
        self.service = service
        self.settings = settings
        self.metrics = metrics
        self.origin = uuid.uuid4().hex
        self._read_token = settings.read_token.get_secret_value()
        self._event_token = settings.event_token.get_secret_value()
        self._session: zenoh.Session | None = None
        self._queryable: Any = None
        self._subscriber: Any = None
        self._worker: threading.Thread | None = None
        self._reload: CoalescedReload | None = None

    def start(self) -> None:
        """Open the session, declare the queryable and subscribe to other replicas' events."""
        s = self.settings
        self._session = zenoh.open(
            zenoh_config(
                s.zenoh_mode, s.zenoh_connect, s.zenoh_listen, s.zenoh_multicast_scouting, s.zenoh_config_file
            )
        )
        self._queryable = self._session.declare_queryable(keys.PATCH_QUERYABLE)
        self._reload = CoalescedReload(
            self.service.refresh, s.event_refresh_interval_s, self.metrics.event_reloads.inc
        )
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
        if self._reload is not None:
            self._reload.close()
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]  # zenoh ships no annotation for close
        self._session = None

    def publish(self, event: TileEvent) -> None:
        """One `tile updated` message per changed tile, then the `tile changed` ones.

        Those are one per tile the changes name, and one per verdict on an earlier change (kind
        `confirmed` or `refuted`).
        """
        if self._session is None:
            return
        payload = event_payload(event, self.origin)
        for tile in event.tiles:
            body = dict(payload, tx=tile.tx, ty=tile.ty, version=event.versions.get(tile, ""))
            self._put(keys.tile_event_key(tile), body)
        if event.changes is None:
            return
        for change in event.changes.tiles:
            self._put(keys.change_event_key(change.tile), change_payload(event, change, self.origin))
        for verdict in event.changes.verdicts:
            self._put(keys.change_event_key(verdict.tile), verdict_payload(event, verdict, self.origin))

    def _put(self, key: str, body: dict[str, Any]) -> None:
        """Publish one event, signed when an event token is set."""
        if self._session is None:
            return
        data = json.dumps(body).encode()
        signature = event_signature(key, data, self._event_token) if self._event_token else None
        self._session.put(key, data, attachment=signature)

    def _on_event(self, sample: Any) -> None:
        # Thin callback: a commit by another replica of the same store means our catalog is stale.
        payload = sample.payload.to_bytes()
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        if accept_tile_event(str(sample.key_expr), payload, attachment, self._event_token) is None:
            self.metrics.events_rejected.inc()
            return
        if json.loads(payload).get("origin") != self.origin and self._reload is not None:
            self._reload.request()

    def _serve_queries(self) -> None:
        for query in self._queryable:
            with query:
                self._answer(query)

    def _answer(self, query: Any) -> None:
        try:
            if not zenoh_authorized(query.attachment, self._read_token):
                raise PermissionDenied("authorization", "a valid read token is required (query attachment)")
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
