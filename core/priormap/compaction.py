"""Tile compaction, the arithmetic: the per-voxel merge of a tile's layers and its stored columns.

A `VoxelState` holds, per 0.2 m voxel of the city frame, the means of every column over the points
of some layers, the number of those points and of the traversals that saw the voxel, and their first
and last time. States of disjoint sets of traversals combine exactly (weighted means, sums, min and
max), so that new traversals are merged into an earlier merged layer without reading its layers again.
Means are kept at full precision (`acc_*` columns of a merged layer); the columns retrieval reads are
rounded from them once per write.

Notation: V voxels, N points, D descriptor width.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from priormap.errors import InvalidArgument
from priormap.mapformat import MERGED_COLUMNS, VOXEL_SIZE_M
from priormap.row_bands import stored_order
from priormap.typing import NDArrayAny
from priormap.voxel_merge import voxel_groups, voxel_keys

# Rows merged in one step: bounds the float64 temporaries (rows x D x 8 bytes).
DEFAULT_BATCH_ROWS = 1 << 19


@dataclass(frozen=True, eq=False)
class VoxelState:
    """Per-voxel merge state over some layers of one tile; one row per voxel, in no particular order.

    Attributes:
        voxel: (V, 3) int64 voxel coordinates, floor(xyz / voxel_m) of the points in float64.
        xyz_city: (V, 3) float64 mean position.
        confidence: (V,) float32 mean.
        rgb: (V, 3) float32 mean.
        descriptor: (V, D) float32 mean.
        merged_points: (V,) int64 points merged.
        traversal_count: (V,) int64 traversals with a point in the voxel.
        first_seen_ns: (V,) int64 earliest start time of those traversals.
        last_seen_ns: (V,) int64 latest end time of those traversals.
    """

    voxel: NDArrayAny
    xyz_city: NDArrayAny
    confidence: NDArrayAny
    rgb: NDArrayAny
    descriptor: NDArrayAny
    merged_points: NDArrayAny
    traversal_count: NDArrayAny
    first_seen_ns: NDArrayAny
    last_seen_ns: NDArrayAny

    @property
    def voxel_count(self) -> int:
        """V."""
        return int(self.voxel.shape[0])

    @classmethod
    def of_layer(
        cls, columns: Mapping[str, NDArrayAny], start_ns: int, end_ns: int, voxel_m: float = VOXEL_SIZE_M
    ) -> VoxelState:
        """The state of one traversal's layer (stored columns xyz_city, confidence, rgb, descriptor)."""
        xyz = columns["xyz_city"]
        n = int(xyz.shape[0])
        if n == 0:
            raise InvalidArgument("xyz_city", "a layer to merge has no points")
        keys = voxel_keys(xyz, voxel_m)
        order, starts = voxel_groups(keys)
        counts = np.diff(np.concatenate((starts, [n])))

        def mean(values: NDArrayAny) -> NDArrayAny:
            sums = np.add.reduceat(values[order].astype(np.float64), starts, axis=0)
            means: NDArrayAny = sums / (counts if sums.ndim == 1 else counts[:, None])
            return means

        v = len(starts)
        return cls(
            voxel=keys[order[starts]],
            xyz_city=mean(xyz),
            confidence=mean(columns["confidence"]).astype(np.float32),
            rgb=mean(columns["rgb"]).astype(np.float32),
            descriptor=mean(columns["descriptor"]).astype(np.float32),
            merged_points=counts.astype(np.int64),
            traversal_count=np.ones(v, np.int64),
            first_seen_ns=np.full(v, start_ns, np.int64),
            last_seen_ns=np.full(v, end_ns, np.int64),
        )

    @classmethod
    def of_merged_layer(cls, columns: Mapping[str, NDArrayAny]) -> VoxelState:
        """The state stored in a merged layer's columns (see `to_columns`)."""
        return cls(
            voxel=columns["voxel"].astype(np.int64),
            xyz_city=columns["acc_xyz_city"].astype(np.float64),
            confidence=columns["acc_confidence"].astype(np.float32),
            rgb=columns["acc_rgb"].astype(np.float32),
            descriptor=columns["acc_descriptor"].astype(np.float32),
            merged_points=columns["merged_points"].astype(np.int64),
            traversal_count=columns["traversal_count"].astype(np.int64),
            first_seen_ns=columns["first_seen_ns"].astype(np.int64),
            last_seen_ns=columns["last_seen_ns"].astype(np.int64),
        )

    def to_columns(self, ty: int) -> dict[str, NDArrayAny]:
        """The stored columns of a merged layer of tile row `ty` (`MERGED_COLUMNS`), in stored order.

        xyz_city, confidence, rgb and descriptor are rounded from the means as a traversal's layer
        stores them, so that retrieval reads a merged layer like any other.
        """
        xyz = self.xyz_city.astype(np.float32)
        order = stored_order(xyz, ty)  # 5 m bands of y, x inside (`priormap.row_bands`)
        columns: dict[str, NDArrayAny] = {
            "xyz_city": xyz,
            "confidence": self.confidence.astype(np.float16),
            "rgb": np.clip(np.rint(self.rgb), 0, 255).astype(np.uint8),
            "descriptor": self.descriptor.astype(np.float16),
            "traversal_count": self.traversal_count.astype(np.uint32),
            "merged_points": self.merged_points.astype(np.uint32),
            "first_seen_ns": self.first_seen_ns,
            "last_seen_ns": self.last_seen_ns,
            "voxel": self.voxel.astype(np.int32),
            "acc_xyz_city": self.xyz_city,
            "acc_confidence": self.confidence,
            "acc_rgb": self.rgb,
            "acc_descriptor": self.descriptor,
        }
        return {name: np.ascontiguousarray(columns[name][order]) for name in MERGED_COLUMNS}


def combine(states: Iterable[VoxelState]) -> VoxelState:
    """The state of the union of disjoint sets of traversals: weighted means, summed counts, min/max times."""
    parts = list(states)
    if not parts:
        raise InvalidArgument("states", "nothing to combine")
    if len(parts) == 1:
        return parts[0]

    def cat(name: str) -> NDArrayAny:
        return np.concatenate([getattr(p, name) for p in parts])

    voxel = cat("voxel")
    order, starts = voxel_groups(voxel)
    weights = cat("merged_points")[order]
    totals = np.add.reduceat(weights, starts)
    w = weights.astype(np.float64)

    def mean(name: str) -> NDArrayAny:
        values = cat(name)[order].astype(np.float64)
        values *= w if values.ndim == 1 else w[:, None]
        sums = np.add.reduceat(values, starts, axis=0)
        means: NDArrayAny = sums / (totals if sums.ndim == 1 else totals[:, None])
        return means

    return VoxelState(
        voxel=voxel[order[starts]],
        xyz_city=mean("xyz_city"),
        confidence=mean("confidence").astype(np.float32),
        rgb=mean("rgb").astype(np.float32),
        descriptor=mean("descriptor").astype(np.float32),
        merged_points=totals,
        traversal_count=np.add.reduceat(cat("traversal_count")[order], starts),
        first_seen_ns=np.minimum.reduceat(cat("first_seen_ns")[order], starts),
        last_seen_ns=np.maximum.reduceat(cat("last_seen_ns")[order], starts),
    )


def merge_layers(
    base: VoxelState | None,
    layers: Iterable[tuple[Mapping[str, NDArrayAny], int, int]],
    voxel_m: float = VOXEL_SIZE_M,
    batch_rows: int = DEFAULT_BATCH_ROWS,
) -> VoxelState:
    """Merge traversals' layers of one tile into `base` (None: from nothing), a batch at a time.

    Args:
        base: the state of an earlier merged layer of the tile, or None.
        layers: (stored columns, start_time_ns, end_time_ns) of each new traversal's layer of the tile;
            none of these traversals may be in `base`.
        voxel_m: voxel edge.
        batch_rows: voxel rows combined at once (bounds memory).

    Returns:
        The merged state.
    """
    state = base
    pending: list[VoxelState] = []
    rows = 0
    for columns, start_ns, end_ns in layers:
        part = VoxelState.of_layer(columns, start_ns, end_ns, voxel_m)
        pending.append(part)
        rows += part.voxel_count
        if rows >= batch_rows:
            state = combine([*([state] if state is not None else []), *pending])
            pending, rows = [], 0
    if pending:
        state = combine([*([state] if state is not None else []), *pending])
    if state is None:
        raise InvalidArgument("layers", "nothing to merge")
    return state
