"""Average pooling of points into voxels (0.2 m in the map): on a dense grid, in torch and in numpy.

Cells are `floor((p - origin) / size)`; the map uses origin 0, so 50 m tiles hold whole voxels. Every path
returns voxels ordered by their linearised cell key, with the mean of every attribute column, and adds
each voxel's points in input order (the sums are bitwise equal across paths). The grid path
(`voxel_grid`, compiled) is the map builder's; torch is its fallback for boxes too wide for a grid.
`VoxelAccumulator` pools a drive chunk by chunk and keeps per-cell sums and counts, so the result equals
pooling all points at once.

Notation:
    N: input points.
    M: occupied voxels.
    A: attribute columns (confidence, RGB, descriptor, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_mapbuilder import voxel_grid

_BITS = 21  # cells per axis in a key: +-2^20 voxels = +-209 km at 0.2 m


def cell_keys(
    xyz: NDArrayF64, size_m: float, origin_m: NDArrayF64 | None = None
) -> tuple[NDArrayI64, NDArrayI64]:
    """(N, 3) integer cells and (N,) int64 linearised keys (order: x, then y, then z)."""
    origin = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    cells = np.floor((xyz - origin) / size_m).astype(np.int64)  # (N, 3)
    return cells, linear_keys(cells, size_m)


def linear_keys(cells: NDArrayI64, size_m: float) -> NDArrayI64:
    """(N,) int64 keys of (N, 3) cells; `InvalidArgument` for a cell out of the keys' range."""
    half = 1 << (_BITS - 1)
    if cells.size and (cells.min() < -half or cells.max() >= half):
        raise InvalidArgument("xyz", f"points span more than {half * size_m:g} m from the grid origin")
    shifted = cells + half
    return (shifted[:, 0] << (2 * _BITS)) | (shifted[:, 1] << _BITS) | shifted[:, 2]


@dataclass(frozen=True, eq=False)
class VoxelSums:
    """Per-cell sums: keys (M,) int64 sorted, xyz_sum (M, 3) f64, attr_sum (M, A) f64, count (M,) int64."""

    keys: NDArrayI64
    xyz_sum: NDArrayF64
    attr_sum: NDArrayF64
    count: NDArrayI64

    def means(self) -> tuple[NDArrayF64, NDArrayF64]:
        """(M, 3) voxel-mean positions and (M, A) attribute means."""
        n = self.count[:, None].astype(np.float64)
        return self.xyz_sum / n, self.attr_sum / n


def voxel_sums(
    xyz: NDArrayF64, attrs: NDArrayF64, size_m: float, origin_m: NDArrayF64 | None = None, threads: int = 0
) -> VoxelSums:
    """Per-cell sums on the dense grid (`voxel_grid`), by sorting where the box is too wide for one.

    `threads`: of the grid path; 0 takes every CPU the process has. The result is the same for any count.
    """
    threads = voxel_grid.check_threads(threads) or voxel_grid.default_threads()
    origin = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    attrs = np.ascontiguousarray(attrs, dtype=np.float64)
    if len(xyz) == 0:
        return VoxelSums(
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, attrs.shape[1])), np.zeros(0, np.int64)
        )
    cells, lo, shape = voxel_grid.point_cells(xyz, size_m, origin, 1 << (_BITS - 1), threads)
    if not voxel_grid.fits(shape):
        return voxel_sums_torch(linear_keys(cells.astype(np.int64), size_m), xyz, attrs)
    return VoxelSums(*voxel_grid.grid_sums(xyz, attrs, cells, lo, shape, _BITS, threads))


def voxel_sums_torch(keys: NDArrayI64, xyz: NDArrayF64, attrs: NDArrayF64) -> VoxelSums:
    """Per-cell sums with `torch.unique(return_inverse)` + `index_add_`."""
    k = torch.from_numpy(np.ascontiguousarray(keys))
    uniq, inverse = torch.unique(k, sorted=True, return_inverse=True)
    m = int(uniq.shape[0])
    values = torch.from_numpy(np.ascontiguousarray(np.concatenate([xyz, attrs], axis=1), dtype=np.float64))
    sums = torch.zeros((m, values.shape[1]), dtype=torch.float64).index_add_(0, inverse, values)
    count = torch.zeros(m, dtype=torch.int64).index_add_(0, inverse, torch.ones_like(inverse))
    s = sums.numpy()
    return VoxelSums(uniq.numpy(), s[:, :3], s[:, 3:], count.numpy())


def voxel_sums_numpy(keys: NDArrayI64, xyz: NDArrayF64, attrs: NDArrayF64) -> VoxelSums:
    """Per-cell sums with a stable sort and `np.add.reduceat` (the numpy path)."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    values = np.concatenate([xyz, attrs], axis=1)[order]
    sums = np.add.reduceat(values, starts, axis=0) if len(keys) else np.zeros((0, values.shape[1]))
    count = np.diff(np.r_[starts, len(keys)]).astype(np.int64)
    return VoxelSums(sorted_keys[starts], sums[:, :3], sums[:, 3:], count)


def merge_sums(parts: list[VoxelSums]) -> VoxelSums:
    """Combine per-chunk sums into one (cells seen in several chunks are summed)."""
    if not parts:
        return VoxelSums(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 0)), np.zeros(0, np.int64))
    keys = np.concatenate([p.keys for p in parts])
    values = np.concatenate(
        [np.concatenate([p.xyz_sum, p.attr_sum, p.count[:, None]], axis=1) for p in parts]
    )
    merged = voxel_sums_torch(keys, values[:, :3], values[:, 3:])
    return VoxelSums(
        merged.keys, merged.xyz_sum, merged.attr_sum[:, :-1], np.rint(merged.attr_sum[:, -1]).astype(np.int64)
    )


def voxel_mean(
    xyz: NDArrayF64,
    attrs: NDArrayF64,
    size_m: float,
    origin_m: NDArrayF64 | None = None,
    backend: str = "grid",
) -> tuple[NDArrayF64, NDArrayF64]:
    """Average-pool points and attributes into voxels; returns (M, 3) and (M, A) means.

    `backend`: "grid" (the dense-grid kernel), "torch" (unique + index_add_) or "numpy" (sort + reduceat).
    """
    if backend == "grid":
        return voxel_sums(xyz, attrs, size_m, origin_m).means()
    _, keys = cell_keys(xyz, size_m, origin_m)
    fn = voxel_sums_torch if backend == "torch" else voxel_sums_numpy
    return fn(keys, xyz, attrs).means()


class VoxelAccumulator:
    """Pools a drive chunk by chunk (each chunk reduced at once, so memory follows the voxels)."""

    def __init__(self, size_m: float) -> None:
        if size_m <= 0:
            raise InvalidArgument("voxel_size_m", "must be positive")
        self.size_m = size_m
        self._parts: list[VoxelSums] = []
        self.points_in = 0

    def add(self, xyz: NDArrayF64, attrs: NDArrayF64) -> None:
        """Add (N, 3) city-frame points with (N, A) attributes."""
        if xyz.shape[0] == 0:
            return
        self._parts.append(voxel_sums(xyz, attrs, self.size_m))
        self.points_in += int(xyz.shape[0])
        if len(self._parts) >= 8:
            self._parts = [merge_sums(self._parts)]

    def result(self) -> VoxelSums:
        """All cells so far."""
        return merge_sums(self._parts)
