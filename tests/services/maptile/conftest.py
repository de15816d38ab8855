"""Fixtures of the map-tile service tests: a service over a fresh local zarr store."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from priormap.mapformat import LayerPoints, TileKey, TraversalManifest, TraversalMeta
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore


def ingest(
    service: MapTileService, meta: TraversalMeta, layers: dict[TileKey, LayerPoints]
) -> TraversalManifest:
    """Write and commit one traversal in-process."""
    session = service.begin_traversal(meta)
    ids = [service.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
    return service.commit_traversal(session, ids)


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    return tmp_path / "map.zarr"


@pytest.fixture
def service(store_path: Path) -> Iterator[MapTileService]:
    svc = MapTileService(MapStore(str(store_path), descriptor_dim=8), cache_bytes=64 << 20)
    yield svc
    svc.close()
