"""Overlap-k coverage subsets from a hand-made catalog, through the service, the store and gRPC messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from priormap import wire
from priormap.errors import InvalidArgument
from priormap.mapformat import TileKey
from priormap_apps.evaluation.coverage import (
    catalog_from_client,
    catalog_from_service,
    catalog_from_store,
    coverage_subsets,
    other_log_coverage,
    overlap_logs,
    tiles_by_log,
    trajectory_tiles,
)
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore

from .helpers import ingest


def T(tx: int, ty: int, city: str = "PIT") -> TileKey:
    return TileKey(city, tx, ty)


# (traversal, log, tiles). By hand, counting other logs per tile:
#   A = {00, 10, 20}: 00 <- B, C; 10 <- B, C; 20 <- B      -> min 1: overlap 1, not 2
#   B = {00, 10, 20}: 00 <- A, C; 10 <- A, C; 20 <- A      -> overlap 1, not 2
#   C = {00, 10} (two traversals): 00 <- A, B; 10 <- A, B  -> overlap 1 and 2
#   D = {55}: nobody                                       -> neither
#   E = MIA/00: another city, covers nothing of PIT        -> neither
TRAVERSALS = [
    ("a1", "log-a", [T(0, 0), T(1, 0)]),
    ("a2", "log-a", [T(2, 0)]),
    ("b1", "log-b", [T(0, 0), T(1, 0), T(2, 0)]),
    ("c1", "log-c", [T(0, 0)]),
    ("c2", "log-c", [T(1, 0)]),
    ("d1", "log-d", [T(5, 5)]),
    ("e1", "log-e", [T(0, 0, "MIA")]),
]
CATALOG = [(log, tuple(tiles)) for _, log, tiles in TRAVERSALS]


def test_overlap_by_hand() -> None:
    assert overlap_logs(CATALOG, 1) == {"log-a", "log-b", "log-c"}
    assert overlap_logs(CATALOG, 2) == {"log-c"}
    assert overlap_logs(CATALOG, 3) == frozenset()
    assert other_log_coverage(tiles_by_log(CATALOG), "log-a") == {T(0, 0): 2, T(1, 0): 2, T(2, 0): 1}
    # a log's own second traversal never counts: without b1, A's tile 20 is covered by nobody
    without_b = [item for item in CATALOG if item[0] != "log-b"]
    assert "log-a" not in overlap_logs(without_b, 1)
    with pytest.raises(InvalidArgument):
        overlap_logs(CATALOG, 0)


def test_candidates_and_trajectory_fallback() -> None:
    xy = np.array([[10.0, 10.0, 0.0], [30.0, 45.0, 0.0]])  # both in PIT tile (0, 0)
    assert trajectory_tiles("PIT", xy) == {T(0, 0)}
    extra = {"log-new": trajectory_tiles("PIT", xy)}
    subsets = coverage_subsets(CATALOG, ["log-a", "log-new", "log-unknown"], (1, 2), extra)
    assert subsets == {1: {"log-a", "log-new"}, 2: {"log-new"}}  # tile 00 <- A, B, C; unknown: no tiles


@pytest.fixture
def service(tmp_path: Path) -> MapTileService:
    svc = MapTileService(MapStore(str(tmp_path / "map.zarr"), descriptor_dim=8), cache_bytes=1 << 20)
    for traversal, log, tiles in TRAVERSALS:
        ingest(svc, traversal, log, tiles)
    return svc


def _normalise(catalog: list[tuple[str, tuple[TileKey, ...]]]) -> dict[str, frozenset[TileKey]]:
    return tiles_by_log(catalog)


def test_adapters_agree_with_the_hand_catalog(service: MapTileService, tmp_path: Path) -> None:
    expected = _normalise(CATALOG)
    assert _normalise(catalog_from_service(service)) == expected
    service.close()
    assert _normalise(catalog_from_store(tmp_path / "map.zarr")) == expected

    class Client:  # the gRPC client's `list_traversals` returns these `TraversalInfo` messages
        def list_traversals(self) -> list[object]:
            local = MapTileService(MapStore(str(tmp_path / "map.zarr"), create=False))
            try:
                return [wire.manifest_to_proto(m) for m in local.list_traversals()]
            finally:
                local.close()

    from_messages = catalog_from_client(Client())
    assert _normalise(from_messages) == expected
    assert overlap_logs(from_messages, 2) == {"log-c"}
