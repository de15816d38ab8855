"""Prometheus metrics of the perception service."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    """Latency by stage, batch sizes, outcomes and prior usage."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "priormap_perception_requests", "Frames handled", ["transport", "code"], registry=self.registry
        )
        self.latency = Histogram(
            "priormap_perception_seconds",
            "Latency by stage",
            ["stage"],
            buckets=_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "priormap_perception_batch_size",
            "Frames per forward pass",
            buckets=(1, 2, 4, 8, 16, 32, 64),
            registry=self.registry,
        )
        self.prior = Counter(
            "priormap_perception_prior", "Prior outcome per frame", ["status"], registry=self.registry
        )
        self.tile_events = Counter(
            "priormap_perception_tile_events",
            "Tile-updated events received, by outcome (rejected: unsigned, badly signed or malformed)",
            ["outcome"],
            registry=self.registry,
        )
        self.streams = Gauge("priormap_perception_streams", "Open vehicle streams", registry=self.registry)
        self.ready = Gauge("priormap_perception_ready", "1 when the model is loaded", registry=self.registry)

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)
