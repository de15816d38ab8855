"""Voxel pooling on a dense grid, slab by slab (compiled with numba): linear in the points, sorted output.

The large arrays are numpy's (allocated here, filled by the kernels): numpy backs them with huge pages,
where arrays allocated inside a kernel fault in 4 KiB at a time (half the run time on 2 M points).

Every coordinate's cell is computed in one pass over the flat input (it vectorises) and the box from
the cells. The box is cut along x into slabs of whole x-cells whose grid of cell indices fits in the
cache (`SLAB_CELLS`). Points are copied, in input order, slab after slab (not when the whole box is one
slab); each slab then marks its occupied cells, numbers them in cell order (x, then y, then z: the
order of the linearised keys) and adds every point to its voxel. Each voxel's points are summed in
input order, so the sums are bitwise those of `voxel.voxel_sums_torch` (and of a sequential sum). A box
whose y-z plane alone exceeds `MAX_PLANE_CELLS` is refused (`fits`), and the caller pools it by sorting
instead.

Notation:
    N: input points.  M: occupied voxels.  W: summed columns (3 + attributes).
    S: slabs.  P: cells of one x-slice of the box (ny * nz).
"""

from __future__ import annotations

import numba
import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI32, NDArrayI64

SLAB_CELLS = 1 << 18
"""Cells of one slab's index grid (int32: 1 MiB, about a core's L2 cache)."""
MAX_PLANE_CELLS = 1 << 24
"""Largest y-z plane (cells) pooled on a grid; wider boxes are sorted instead."""


BLOCK_VALUES = 3 * 1024
"""Coordinates per block of `_cells`: whole points, the origin repeated beside them (contiguous, so the
division vectorises; reading (N, 3) by point does not)."""


@numba.njit(cache=True, nogil=True)
def _cells(flat: NDArrayF64, size_m: float, origin_m: NDArrayF64, limit: int, out: NDArrayI32) -> None:
    """Fills (3N,) `out` with the cells of (3N,) point coordinates; `limit` where one is unfit.

    A cell must lie in [-limit, limit); a coordinate that is not finite or lands outside gets `limit`.
    """
    bound, unfit = float(limit), np.int32(limit)
    origins = np.empty(BLOCK_VALUES)
    for k in range(BLOCK_VALUES):
        origins[k] = origin_m[k % 3]
    blocks = flat.shape[0] // BLOCK_VALUES
    for b in range(blocks + 1):
        base = b * BLOCK_VALUES
        for k in range(min(BLOCK_VALUES, flat.shape[0] - base)):
            v = np.floor((flat[base + k] - origins[k]) / size_m)
            out[base + k] = np.int32(v) if (v >= -bound) & (v < bound) else unfit


@numba.njit(cache=True, nogil=True)
def _bounds(cells: NDArrayI32) -> tuple[NDArrayI64, NDArrayI64]:
    """The lowest and highest of (N, 3) `cells` per axis."""
    lo0 = lo1 = lo2 = np.int32(np.iinfo(np.int32).max)
    hi0 = hi1 = hi2 = np.int32(np.iinfo(np.int32).min)
    for i in range(cells.shape[0]):
        lo0, hi0 = min(lo0, cells[i, 0]), max(hi0, cells[i, 0])
        lo1, hi1 = min(lo1, cells[i, 1]), max(hi1, cells[i, 1])
        lo2, hi2 = min(lo2, cells[i, 2]), max(hi2, cells[i, 2])
    return np.array([lo0, lo1, lo2], np.int64), np.array([hi0, hi1, hi2], np.int64)


@numba.njit(cache=True, nogil=True)
def _slab_cells(
    cells: NDArrayI32, lo: NDArrayI64, shape: NDArrayI64, width: int, slab: NDArrayI32, local: NDArrayI32
) -> None:
    """Fills (N,) `slab` and (N,) `local`, the cell index inside its slab, of every point."""
    ny, nz = shape[1], shape[2]
    for i in range(cells.shape[0]):
        cx, cy, cz = cells[i, 0] - lo[0], cells[i, 1] - lo[1], cells[i, 2] - lo[2]
        s = cx // width
        slab[i] = s
        local[i] = ((cx - s * width) * ny + cy) * nz + cz


@numba.njit(cache=True, nogil=True)
def _box_cells(cells: NDArrayI32, lo: NDArrayI64, shape: NDArrayI64, local: NDArrayI32) -> None:
    """Fills (N,) `local`, the cell index inside a box of one slab, in int32 arithmetic (it vectorises)."""
    ny, nz = np.int32(shape[1]), np.int32(shape[2])
    first = np.int32((lo[0] * shape[1] + lo[1]) * shape[2] + lo[2])
    for i in range(cells.shape[0]):
        local[i] = (cells[i, 0] * ny + cells[i, 1]) * nz + cells[i, 2] - first


@numba.njit(cache=True, nogil=True)
def _group_by_slab(
    xyz: NDArrayF64,
    attrs: NDArrayF64,
    slab: NDArrayI32,
    local: NDArrayI32,
    starts: NDArrayI64,
    out_xyz: NDArrayF64,
    out_attrs: NDArrayF64,
    cells: NDArrayI32,
) -> None:
    """Copies points, attributes and cells slab after slab (input order inside); fills (S + 1,) starts."""
    n, a = xyz.shape[0], attrs.shape[1]
    for i in range(n):
        starts[slab[i] + 1] += 1
    for s in range(starts.shape[0] - 1):
        starts[s + 1] += starts[s]
    fill = starts[:-1].copy()
    for i in range(n):
        j = fill[slab[i]]
        fill[slab[i]] = j + 1
        cells[j] = local[i]
        for k in range(3):
            out_xyz[j, k] = xyz[i, k]
        for k in range(a):
            out_attrs[j, k] = attrs[i, k]


@numba.njit(cache=True, nogil=True)
def _number_voxels(
    cells: NDArrayI32, starts: NDArrayI64, slab_cells: int, voxel: NDArrayI64, voxel_cell: NDArrayI64
) -> int:
    """Numbers the voxels in cell order; returns M.

    Fills (N,) `voxel`, the voxel of every point, and `voxel_cell[v]`, the box cell of voxel v.
    """
    grid = np.zeros(slab_cells, np.int32)
    m = 0
    for s in range(starts.shape[0] - 1):
        b, e = starts[s], starts[s + 1]
        for j in range(b, e):
            grid[cells[j]] = 1
        first = m
        for c in range(slab_cells):
            if grid[c]:
                grid[c] = m - first + 1
                voxel_cell[m] = s * slab_cells + c
                m += 1
        for j in range(b, e):
            voxel[j] = first + grid[cells[j]] - 1
        for v in range(first, m):
            grid[voxel_cell[v] - s * slab_cells] = 0
    return m


@numba.njit(cache=True, nogil=True)
def _sum(xyz: NDArrayF64, attrs: NDArrayF64, voxel: NDArrayI64, sums: NDArrayF64, count: NDArrayI64) -> None:
    """Adds into zeroed (M, W) `sums` of xyz and attributes and (M,) `count`, each voxel's points in order."""
    a = attrs.shape[1]
    for j in range(xyz.shape[0]):
        v = voxel[j]
        for k in range(3):
            sums[v, k] += xyz[j, k]
        for k in range(a):
            sums[v, 3 + k] += attrs[j, k]
        count[v] += 1


@numba.njit(cache=True, nogil=True)
def _voxel_keys(
    voxel_cell: NDArrayI64,
    width: int,
    slab_cells: int,
    shape: NDArrayI64,
    lo: NDArrayI64,
    bits: int,
    keys: NDArrayI64,
) -> None:
    """Fills (M,) `keys` of the voxels' box cells: x, y, z in `bits` each, offset by 2^(bits - 1)."""
    ny, nz, half = shape[1], shape[2], np.int64(1) << (bits - 1)
    plane = ny * nz
    for v in range(voxel_cell.shape[0]):
        s = voxel_cell[v] // slab_cells
        inside = voxel_cell[v] - s * slab_cells
        cx = s * width + inside // plane + lo[0] + half
        cy = (inside % plane) // nz + lo[1] + half
        cz = inside % nz + lo[2] + half
        keys[v] = (cx << (2 * bits)) | (cy << bits) | cz


def slab_width(shape: NDArrayI64) -> int:
    """x-cells per slab: as many whole x-slices as fit in `SLAB_CELLS` (at least one)."""
    return max(1, SLAB_CELLS // int(shape[1] * shape[2]))


def point_cells(
    xyz: NDArrayF64, size_m: float, origin_m: NDArrayF64, limit: int
) -> tuple[NDArrayI32, NDArrayI64, NDArrayI64]:
    """(N, 3) cells of N > 0 points, the lowest cell and the box shape; `InvalidArgument` if one is unfit."""
    cells = np.empty((len(xyz), 3), np.int32)
    _cells(np.ascontiguousarray(xyz).ravel(), size_m, origin_m, limit, cells.ravel())
    lo, hi = _bounds(cells)
    if hi.max() >= limit:
        if not np.isfinite(xyz).all():
            raise InvalidArgument("xyz", "a point coordinate is not finite")
        raise InvalidArgument("xyz", f"points span more than {limit * size_m:g} m from the grid origin")
    return cells, lo, hi - lo + 1


def fits(shape: NDArrayI64) -> bool:
    """Whether a box of this shape is pooled on the grid (its y-z plane is not too wide)."""
    return int(shape[1]) * int(shape[2]) <= MAX_PLANE_CELLS


def grid_sums(
    xyz: NDArrayF64, attrs: NDArrayF64, cells: NDArrayI32, lo: NDArrayI64, shape: NDArrayI64, key_bits: int
) -> tuple[NDArrayI64, NDArrayF64, NDArrayI64]:
    """(M,) sorted keys, (M, W) sums of xyz and attributes, (M,) counts of N > 0 points.

    A key holds a voxel's cell x, y, z in `key_bits` each, offset by 2^(key_bits - 1) (`voxel.linear_keys`;
    the cells must lie within that offset, as `point_cells` checks).
    """
    width = slab_width(shape)
    slabs = -(-int(shape[0]) // width)
    n = len(xyz)
    local = np.empty(n, np.int32)
    if slabs == 1:  # the whole box in one cache-sized grid: no copy
        _box_cells(cells, lo, shape, local)
        starts = np.array([0, n], np.int64)
    else:
        slab = np.empty(n, np.int32)
        _slab_cells(cells, lo, shape, width, slab, local)
        starts, grouped = np.zeros(slabs + 1, np.int64), np.empty(n, np.int32)
        out_xyz, out_attrs = np.empty_like(xyz), np.empty_like(attrs)
        _group_by_slab(xyz, attrs, slab, local, starts, out_xyz, out_attrs, grouped)
        xyz, attrs, local = out_xyz, out_attrs, grouped
    slab_cells = width * int(shape[1] * shape[2])
    voxel, voxel_cell = np.empty(n, np.int64), np.empty(n, np.int64)
    m = _number_voxels(local, starts, slab_cells, voxel, voxel_cell)
    voxel_cell = voxel_cell[:m]
    sums, count = np.zeros((m, 3 + attrs.shape[1])), np.zeros(m, np.int64)
    _sum(xyz, attrs, voxel, sums, count)
    keys = np.empty(m, np.int64)
    _voxel_keys(voxel_cell, width, slab_cells, shape, lo, key_bits, keys)
    return keys, sums, count
