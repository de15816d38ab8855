"""Prometheus metrics of the map-tile service (one registry per service instance)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """Request counts and latencies by transport, method and outcome; cache and catalog gauges."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "priormap_maptile_requests",
            "Requests handled",
            ["transport", "method", "code"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "priormap_maptile_request_seconds",
            "Request latency",
            ["transport", "method"],
            buckets=_LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.patch_points = Counter(
            "priormap_maptile_patch_points", "Points returned in patches", registry=self.registry
        )
        self.patch_bytes = Counter(
            "priormap_maptile_patch_bytes", "Bytes returned in patches", registry=self.registry
        )
        self.cache_bytes = Gauge(
            "priormap_maptile_cache_bytes", "Bytes of decoded layers cached", registry=self.registry
        )
        self.cache_hits = Gauge(
            "priormap_maptile_cache_hits", "Cache hits since start", registry=self.registry
        )
        self.cache_misses = Gauge(
            "priormap_maptile_cache_misses", "Cache misses since start", registry=self.registry
        )
        # Catalog sizes describe the map: exported only while reads need no token (see rest.py).
        self.catalog_registry = CollectorRegistry()
        self.traversals = Gauge(
            "priormap_maptile_traversals", "Committed traversals", registry=self.catalog_registry
        )
        self.layers = Gauge("priormap_maptile_layers", "Committed layers", registry=self.catalog_registry)
        self.event_reloads = Counter(
            "priormap_maptile_event_reloads",
            "Catalog reloads caused by other replicas' tile events",
            registry=self.registry,
        )
        self.events_rejected = Counter(
            "priormap_maptile_events_rejected",
            "Tile events dropped: malformed or without a valid signature",
            registry=self.registry,
        )
        self.open_uploads = Gauge(
            "priormap_maptile_open_uploads", "Layer uploads in progress", registry=self.registry
        )
        self.upload_bytes = Gauge(
            "priormap_maptile_upload_buffer_bytes",
            "Layer bytes buffered by uploads in progress",
            registry=self.registry,
        )

    def render(self, with_catalog: bool) -> bytes:
        """The text exposition format; catalog sizes only when `with_catalog`."""
        text = generate_latest(self.registry)
        return text + generate_latest(self.catalog_registry) if with_catalog else text
