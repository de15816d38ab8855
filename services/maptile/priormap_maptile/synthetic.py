"""Procedurally generated traversal layers, for the benchmark, the demo and tests of the service.

Points imitate a voxelised street scene: a ground surface at 0.2 m spacing with jitter, a few
vertical structures, confidences in [0.5, 1], colours and unit-norm descriptors. They are not a
reconstruction of anything; the map builder produces real layers.
"""

from __future__ import annotations

import math

import numpy as np

from priormap.mapformat import TILE_SIZE_M, LayerPoints, TileKey, TraversalMeta


def synthetic_tile_layer(
    tile: TileKey, points: int, descriptor_dim: int, rng: np.random.Generator
) -> LayerPoints:
    """One layer of `points` points spread over `tile`."""
    x0, y0, _, _ = tile.bounds_m
    # Keep a margin to the tile edge so float32 rounding never moves a point into a neighbour.
    span = TILE_SIZE_M - 1e-3
    xy = rng.random((points, 2)) * span + np.array([x0, y0])
    ground = rng.random(points) < 0.8
    z = np.where(
        ground, 0.05 * np.sin(xy[:, 0] / 7.0) + rng.normal(0, 0.02, points), rng.random(points) * 6.0
    )
    xyz = np.column_stack([xy, z]).astype(np.float32)
    confidence = (0.5 + 0.5 * rng.random(points)).astype(np.float16)
    rgb = rng.integers(0, 256, (points, 3), dtype=np.uint8)
    descriptor = rng.standard_normal((points, descriptor_dim)).astype(np.float32)
    if descriptor_dim:
        descriptor /= np.linalg.norm(descriptor, axis=1, keepdims=True)
    return LayerPoints(xyz, confidence, rgb, descriptor.astype(np.float16))


def synthetic_traversal(
    traversal_index: int,
    *,
    city: str = "SYN",
    tiles: list[TileKey] | None = None,
    points_per_tile: int = 2000,
    descriptor_dim: int = 64,
    start_time_ns: int = 1_700_000_000_000_000_000,
    seed: int = 0,
) -> tuple[TraversalMeta, dict[TileKey, LayerPoints]]:
    """A traversal's metadata and layers; traversal i starts i hours after `start_time_ns`."""
    rng = np.random.default_rng([seed, traversal_index])
    if tiles is None:
        tiles = [TileKey(city, tx, ty) for tx in range(-1, 2) for ty in range(-1, 2)]
    start = start_time_ns + traversal_index * 3600 * 10**9
    meta = TraversalMeta(
        traversal_id=f"trav-{traversal_index:04d}",
        log_id=f"log-{traversal_index:04d}",
        city=city,
        start_time_ns=start,
        end_time_ns=start + 30 * 10**9,
        builder_version="synthetic",
        feature_backend="synthetic",
        descriptor_dim=descriptor_dim,
    )
    count = max(1, points_per_tile)
    layers = {}
    for tile in tiles:
        jitter = 1.0 + 0.2 * math.sin(traversal_index + tile.tx * 3 + tile.ty)
        layers[tile] = synthetic_tile_layer(tile, max(1, int(count * jitter)), descriptor_dim, rng)
    return meta, layers
