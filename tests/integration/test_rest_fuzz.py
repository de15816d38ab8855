"""REST fuzzing of both FastAPI apps (map-tile and perception) against their own OpenAPI documents.

Real processes on loopback; schemathesis generates schema-valid (positive) and schema-breaking (negative)
requests for every operation, a bounded number each. No answer may be a 5xx, every answer must match the
documented status codes, content types and response schemas, and no file outside the map store may change.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from priormap.mapformat import TileKey
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import start_maptile, start_perception, stop_process

EXAMPLES_PER_OPERATION = 25  # per generation mode; about 30 s for both apps on a loaded 2-core machine
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@dataclass
class FuzzReport:
    requests: int = 0
    statuses: collections.Counter[int] = field(default_factory=collections.Counter)
    failures: collections.Counter[tuple[str, str, str]] = field(default_factory=collections.Counter)
    seconds: float = 0.0

    def summary(self) -> str:
        statuses, failures = dict(sorted(self.statuses.items())), dict(self.failures)
        return f"{self.requests} requests in {self.seconds:.1f} s, statuses {statuses}, failures {failures}"


def _snapshot(root: Path, store: Path) -> dict[str, tuple[int, int]]:
    """Size and mtime of every file under `root` but the store and the service logs."""
    out = {}
    for path in root.rglob("*"):
        if path.is_file() and not path.is_relative_to(store) and path.suffix != ".log":
            stat = path.stat()
            out[str(path.relative_to(root))] = (stat.st_size, stat.st_mtime_ns)
    return out


def _fuzz(app: str, base_url: str, report: FuzzReport) -> None:
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json", timeout=30)
    start = time.monotonic()
    for result in schema.get_all_operations():
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            _fuzz_operation(app, base_url, result.ok(), mode, report)
    report.seconds += time.monotonic() - start


def _fuzz_operation(
    app: str, base_url: str, operation: Any, mode: GenerationMode, report: FuzzReport
) -> None:
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        response = case.call(base_url=base_url, timeout=60)
        report.requests += 1
        report.statuses[response.status_code] += 1
        try:
            case.validate_response(response, checks=CHECKS)
        except BaseExceptionGroup as group:  # schemathesis' FailureGroup: record it and keep fuzzing
            for failure in group.exceptions:
                title = getattr(failure, "title", type(failure).__name__)
                report.failures[(app, operation.label, title)] += 1

    try:
        run()
    except Unsatisfiable:  # an operation without parameters has nothing to break
        return


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("fuzz")
    workdir = root / "workdir"  # the services' working directory: relative paths would land here
    workdir.mkdir()
    store = root / "map.zarr"
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    maptile = start_maptile(store, root / "logs", zenoh=False, cwd=workdir)
    try:
        with MapTileClient(maptile.grpc_target) as client:
            tiles = [TileKey("SYN", 0, 0)]
            meta, layers = synthetic_traversal(0, city="SYN", tiles=tiles, points_per_tile=200)
            client.ingest_traversal(meta, layers)
        perception = start_perception(checkpoint, maptile.grpc_target, root / "logs", cwd=workdir)
        try:
            yield {"root": root, "store": store, "maptile": maptile, "perception": perception}
        finally:
            stop_process(perception.proc)
    finally:
        stop_process(maptile.proc)


def test_rest_fuzz_finds_no_5xx_no_schema_violation_and_writes_nothing_outside_the_store(
    services: dict[str, Any],
) -> None:
    before = _snapshot(services["root"], services["store"])
    report = FuzzReport()
    _fuzz("maptile", services["maptile"].http_base, report)
    _fuzz("perception", services["perception"].http_base, report)
    print(f"\nREST fuzz: {report.summary()}")
    assert report.requests >= 100, report.summary()
    assert not [s for s in report.statuses if s >= 500], report.summary()
    assert not report.failures, report.summary()
    assert _snapshot(services["root"], services["store"]) == before
    assert services["maptile"].proc.poll() is None and services["perception"].proc.poll() is None
