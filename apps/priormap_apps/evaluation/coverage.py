"""Coverage subsets "overlap k": logs whose every 50 m tile is covered by at least k other logs.

The rule works on a list of (log_id, tiles) pairs, one per committed traversal, so it serves the map
catalog from the service object, the gRPC client or a store path alike (the adapters below). A log
with several traversals covers the union of their tiles; a tile's coverage counts distinct *other* log
ids (the log's own traversals never count, as retrieval excludes them).

A log that is evaluated but absent from the catalog (not built into the map) can be given the tiles of
its ego trajectory (`trajectory_tiles`), the tiles that its own map layers would cover at least.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from priormap.errors import InvalidArgument
from priormap.mapformat import TileKey
from priormap.typing import NDArrayF64

LogTiles = tuple[str, tuple[TileKey, ...]]
"""(log_id, tiles) of one traversal."""


def tiles_by_log(traversals: Iterable[tuple[str, Iterable[TileKey]]]) -> dict[str, frozenset[TileKey]]:
    """The union of the tiles of each log's traversals."""
    out: dict[str, set[TileKey]] = {}
    for log_id, tiles in traversals:
        out.setdefault(str(log_id), set()).update(tiles)
    return {log: frozenset(tiles) for log, tiles in out.items()}


def other_log_coverage(log_tiles: Mapping[str, frozenset[TileKey]], log_id: str) -> dict[TileKey, int]:
    """For each tile of `log_id`: how many other logs cover it."""
    mine = log_tiles.get(log_id, frozenset())
    counts = dict.fromkeys(mine, 0)
    for other, tiles in log_tiles.items():
        if other == log_id:
            continue
        for tile in tiles & mine:
            counts[tile] += 1
    return counts


def overlap_logs(
    traversals: Iterable[tuple[str, Iterable[TileKey]]],
    k: int,
    logs: Iterable[str] | None = None,
    extra_tiles: Mapping[str, Iterable[TileKey]] | None = None,
) -> frozenset[str]:
    """The logs for "overlap k": every tile they cover is covered by >= k other logs.

    Args:
        traversals: (log_id, tiles) of every committed traversal (the catalog).
        k: required number of other logs (>= 1).
        logs: candidate logs (None: every log of the catalog).
        extra_tiles: tiles of candidate logs that are not in the catalog (e.g. `trajectory_tiles`);
            they are used only for those logs and never count as coverage of others.

    Returns:
        The candidates that qualify; a candidate with no known tiles never qualifies.

    Raises:
        InvalidArgument: k < 1.
    """
    if k < 1:
        raise InvalidArgument("k", f"must be >= 1, got {k}")
    catalog = tiles_by_log(traversals)
    candidates = sorted(catalog) if logs is None else sorted(set(logs))
    extra = {log: frozenset(tiles) for log, tiles in (extra_tiles or {}).items()}
    qualified = set()
    for log in candidates:
        if log in catalog:
            counts = other_log_coverage(catalog, log)
        elif extra.get(log):
            counts = other_log_coverage({**catalog, log: extra[log]}, log)
        else:
            continue
        if counts and min(counts.values()) >= k:
            qualified.add(log)
    return frozenset(qualified)


def trajectory_tiles(city: str, xy_city_m: NDArrayF64) -> frozenset[TileKey]:
    """The tiles that an (N, 2) or (N, 3) city-frame ego trajectory passes through."""
    xy = np.asarray(xy_city_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] < 2:
        raise InvalidArgument("xy_city_m", f"expected (N, 2) positions, got {xy.shape}")
    return frozenset(TileKey.of_point(city, float(x), float(y)) for x, y in xy[:, :2])


# ------------------------------------------------------------------------------------------ adapters


def catalog_from_manifests(manifests: Iterable[Any]) -> list[LogTiles]:
    """(log_id, tiles) of `TraversalManifest`s (`MapTileService.list_traversals()`)."""
    return [(str(m.meta.log_id), tuple(m.tiles)) for m in manifests]


def catalog_from_service(service: Any) -> list[LogTiles]:
    """(log_id, tiles) of every traversal of an in-process `MapTileService`."""
    return catalog_from_manifests(service.list_traversals())


def catalog_from_client(client: Any) -> list[LogTiles]:
    """(log_id, tiles) of every traversal from a `MapTileClient` (gRPC `TraversalInfo` messages)."""
    return [
        (str(info.meta.log_id), tuple(TileKey(str(t.city), int(t.tx), int(t.ty)) for t in info.tiles))
        for info in client.list_traversals()
    ]


def catalog_from_store(path: Path) -> list[LogTiles]:
    """(log_id, tiles) of every traversal of a map store, opened read-only through the service object."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(path), create=False))
    try:
        return catalog_from_service(service)
    finally:
        service.close()


def catalog_from_address(target: str, token: str = "", timeout_s: float = 30.0) -> list[LogTiles]:
    """(log_id, tiles) of every traversal of a running map-tile service (gRPC address)."""
    from priormap_client import MapTileClient

    with MapTileClient(target, token=token, timeout_s=timeout_s) as client:
        return catalog_from_client(client)


def coverage_subsets(
    catalog: Sequence[LogTiles],
    logs: Iterable[str],
    ks: Iterable[int] = (1, 2),
    extra_tiles: Mapping[str, Iterable[TileKey]] | None = None,
) -> dict[int, frozenset[str]]:
    """`overlap_logs` of the evaluated `logs` for each k."""
    candidates = sorted(set(logs))
    return {k: overlap_logs(catalog, k, candidates, extra_tiles) for k in ks}
