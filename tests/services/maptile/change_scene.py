"""A small map with one change, shared by the map-change tests: two drives over two tiles of SYN.

`trav-0` (the older drive) has points in tiles T and U, among them P (in T) and R (in U). `trav-1`
starts an hour later, has a layer in T only, with its own point Q in P's voxel, and finds:

- in T: P's voxel seen through (removed), 1 changed cell of 400 observed;
- in U, where it has no layer: R's voxel seen through, and 3 repainted cells (appearance) of 100.
"""

from __future__ import annotations

import numpy as np

from priormap.changes import (
    KIND_APPEARANCE,
    KIND_REMOVED,
    TileChange,
    TraversalChanges,
    cells_of,
    voxels_of,
)
from priormap.mapformat import LayerPoints, TileKey, TraversalMeta

D = 8
CITY = "SYN"
T = TileKey(CITY, 0, 0)
U = TileKey(CITY, 1, 0)
P = (10.1, 10.1, 0.1)  # trav-0's point in T, contradicted by trav-1
Q = (10.15, 10.05, 0.15)  # trav-1's own point in P's voxel
R = (60.3, 20.3, 0.1)  # trav-0's point in U, contradicted by trav-1
T0_POINTS = {T: [P, (20.0, 20.0, 0.1), (30.0, 30.0, 0.1)], U: [R, (70.0, 30.0, 0.1)]}
T1_POINTS = {T: [Q, (40.0, 40.0, 0.2)]}
START_NS = 1_700_000_000_000_000_000


def layer(xyz: list[tuple[float, float, float]]) -> LayerPoints:
    """A layer of these points (colours and descriptors of no interest)."""
    points = np.asarray(xyz, np.float32)
    n = len(points)
    return LayerPoints(
        points, np.ones(n, np.float16), np.zeros((n, 3), np.uint8), np.zeros((n, D), np.float16)
    )


def meta(i: int, city: str = CITY) -> TraversalMeta:
    """Traversal i: trav-i of log-i, 30 s long, i hours after START_NS."""
    start = START_NS + i * 3600 * 10**9
    return TraversalMeta(f"trav-{i}", f"log-{i}", city, start, start + 30 * 10**9, descriptor_dim=D)


def layers(points: dict[TileKey, list[tuple[float, float, float]]]) -> dict[TileKey, LayerPoints]:
    """A traversal's layers."""
    return {tile: layer(xyz) for tile, xyz in points.items()}


def trav1_changes(traversal: TraversalMeta | None = None) -> TraversalChanges:
    """What trav-1 (or `traversal`, with its ids) found."""
    m = traversal or meta(1)
    appearance = np.array([[140, 60], [141, 60], [142, 61]])
    return TraversalChanges(
        m.traversal_id,
        m.city,
        m.start_time_ns,
        (
            TileChange(T, cells_of(np.array([P])), [KIND_REMOVED], voxels_of(np.array([P])), 400),
            TileChange(
                U,
                np.vstack([cells_of(np.array([R])), appearance]),
                [KIND_REMOVED, KIND_APPEARANCE, KIND_APPEARANCE, KIND_APPEARANCE],
                voxels_of(np.array([R])),
                100,
            ),
        ),
    )


def has_point(xyz: np.ndarray, point: tuple[float, float, float], atol: float = 1e-4) -> bool:
    """Whether the (N, 3) points hold `point`."""
    return bool(np.any(np.all(np.abs(np.asarray(xyz, np.float64) - point) < atol, axis=1)))
