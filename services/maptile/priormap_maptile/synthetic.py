"""Procedurally generated traversal layers, for the benchmark, the demo and tests of the service.

Points imitate a voxelised street scene: a ground surface at 0.2 m spacing with jitter, a few
vertical structures, confidences in [0.5, 1], colours and unit-norm descriptors. They are not a
reconstruction of anything; the map builder produces real layers.

`synthetic_traversal` draws every traversal's points afresh. `synthetic_revisit` instead observes a
fixed scene per tile (`synthetic_scene`), as repeated drives down one street do: each drive sees a
random part of the same surfaces, with sub-voxel noise, so that merged layers saturate with drives.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from priormap.mapformat import TILE_SIZE_M, VOXEL_SIZE_M, LayerPoints, TileKey, TraversalMeta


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
    meta = _traversal_meta(traversal_index, city, descriptor_dim, start_time_ns)
    count = max(1, points_per_tile)
    layers = {}
    for tile in tiles:
        jitter = 1.0 + 0.2 * math.sin(traversal_index + tile.tx * 3 + tile.ty)
        layers[tile] = synthetic_tile_layer(tile, max(1, int(count * jitter)), descriptor_dim, rng)
    return meta, layers


def _traversal_meta(
    traversal_index: int, city: str, descriptor_dim: int, start_time_ns: int
) -> TraversalMeta:
    """Traversal i: ids trav-i and log-i, 30 s long, starting i hours after `start_time_ns`."""
    start = start_time_ns + traversal_index * 3600 * 10**9
    return TraversalMeta(
        traversal_id=f"trav-{traversal_index:04d}",
        log_id=f"log-{traversal_index:04d}",
        city=city,
        start_time_ns=start,
        end_time_ns=start + 30 * 10**9,
        builder_version="synthetic",
        feature_backend="synthetic",
        descriptor_dim=descriptor_dim,
    )


_SCENE_LEVELS = 30  # structure voxels above the ground, 0.2 m each (6 m)
_SCENE_NOISE_M = 0.06  # observation noise, below half a voxel: a point stays in its scene voxel


def synthetic_scene(tile: TileKey, points: int, descriptor_dim: int, seed: int = 0) -> LayerPoints:
    """A fixed scene of one tile: `points` distinct voxel centres (80 % ground, 20 % structures up to 6 m)."""
    rng = np.random.default_rng([seed, tile.tx + (1 << 31), tile.ty + (1 << 31)])
    cells = round(TILE_SIZE_M / VOXEL_SIZE_M)  # per side
    ground = min(cells * cells, int(0.8 * points))
    structure = min(cells * cells * _SCENE_LEVELS, max(1, points - ground))
    flat = rng.choice(cells * cells, ground, replace=False)
    tall = rng.choice(cells * cells * _SCENE_LEVELS, structure, replace=False)
    ix = np.concatenate([flat // cells, (tall // _SCENE_LEVELS) // cells])
    iy = np.concatenate([flat % cells, (tall // _SCENE_LEVELS) % cells])
    iz = np.concatenate([np.zeros(ground, np.int64), tall % _SCENE_LEVELS + 1])
    x0, y0, _, _ = tile.bounds_m
    xyz = np.column_stack(
        [x0 + (ix + 0.5) * VOXEL_SIZE_M, y0 + (iy + 0.5) * VOXEL_SIZE_M, (iz + 0.5) * VOXEL_SIZE_M]
    )
    n = len(ix)
    descriptor = rng.standard_normal((n, descriptor_dim)).astype(np.float32)
    if descriptor_dim:
        descriptor /= np.linalg.norm(descriptor, axis=1, keepdims=True)
    return LayerPoints(
        xyz.astype(np.float32),
        (0.5 + 0.5 * rng.random(n)).astype(np.float16),
        rng.integers(0, 256, (n, 3), dtype=np.uint8),
        descriptor.astype(np.float16),
    ).in_stored_order(tile)


def observe_scene(scene: LayerPoints, seen_fraction: float, rng: np.random.Generator) -> LayerPoints:
    """One drive's layer of a scene: a random `seen_fraction` of its voxels, each point and value noisy."""
    keep = rng.random(scene.point_count) < seen_fraction
    keep[rng.integers(scene.point_count)] = True  # a layer has at least one point
    k = int(np.count_nonzero(keep))
    xyz = scene.xyz_city[keep] + rng.uniform(-_SCENE_NOISE_M, _SCENE_NOISE_M, (k, 3)).astype(np.float32)
    confidence = np.clip(scene.confidence[keep] + rng.normal(0, 0.05, k), 0.0, 1.0)
    rgb = np.clip(scene.rgb[keep] + rng.normal(0, 8.0, (k, 3)), 0, 255)
    descriptor = scene.descriptor[keep].astype(np.float32)
    descriptor += rng.normal(0, 0.05, descriptor.shape).astype(np.float32)
    if descriptor.shape[1]:
        descriptor /= np.linalg.norm(descriptor, axis=1, keepdims=True)
    return LayerPoints(
        xyz.astype(np.float32),
        confidence.astype(np.float16),
        np.rint(rgb).astype(np.uint8),
        descriptor.astype(np.float16),
    )


def synthetic_revisit(
    traversal_index: int,
    scenes: Mapping[TileKey, LayerPoints],
    *,
    city: str = "SYN",
    seen_fraction: float = 0.8,
    start_time_ns: int = 1_700_000_000_000_000_000,
    seed: int = 0,
) -> tuple[TraversalMeta, dict[TileKey, LayerPoints]]:
    """A traversal that drives through every tile of `scenes` again: metadata and one layer per tile."""
    rng = np.random.default_rng([seed, traversal_index])
    descriptor_dim = next(iter(scenes.values())).descriptor_dim
    meta = _traversal_meta(traversal_index, city, descriptor_dim, start_time_ns)
    return meta, {tile: observe_scene(scene, seen_fraction, rng) for tile, scene in sorted(scenes.items())}
