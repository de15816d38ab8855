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

Threads: the kernels release the GIL and run on a pool of Python threads (`threads`, by default every
CPU the process has), each on its own share: a range of points (cells, the copy by slab, at positions
counted per share so input order is kept), a set of slabs (numbering) or a set of columns (sums: one
thread adds the positions, another the attributes, each into its own array; beyond two threads each
also takes a range of voxels). Every voxel's column is still summed by one thread in input order, so
the result does not depend on the thread count (tests). Python threads,
not numba's parallel layers: those are either not safe to call from several threads or not after a fork.

Notation:
    N: input points.  M: occupied voxels.  A: attribute columns.
    S: slabs.  P: cells of one x-slice of the box (ny * nz).  T: threads.
"""

from __future__ import annotations

import functools
import itertools
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any

import numba
import numpy as np

from priormap.cpus import available_cpus
from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI32, NDArrayI64

SLAB_CELLS = 1 << 16
"""Cells of one slab's index grid (int32: 256 KiB, half a core's L2 cache on the development machine; 1 MiB
grids took 30 % longer on the sparse input, 128 KiB ones cut a 251 x 251 street into two slabs)."""
MAX_PLANE_CELLS = 1 << 24
"""Largest y-z plane (cells) pooled on a grid; wider boxes are sorted instead."""


BLOCK_VALUES = 3 * 1024
"""Coordinates per block of `_cells`: whole points, the origin repeated beside them (contiguous, so the
division vectorises; reading (N, 3) by point does not)."""


@numba.njit(cache=True, nogil=True)
def _cells(
    flat: NDArrayF64, size_m: float, origin_m: NDArrayF64, limit: int, out: NDArrayI32, bounds: NDArrayI64
) -> None:
    """Fills (3N,) `out` with the cells of (3N,) point coordinates, and (6,) `bounds` (lowest, highest).

    A cell must lie in [-limit, limit); a coordinate that is not finite or lands outside gets `limit`.
    """
    bound, unfit = float(limit), np.int32(limit)
    origins = np.empty(BLOCK_VALUES)
    for k in range(BLOCK_VALUES):
        origins[k] = origin_m[k % 3]
    lo0 = lo1 = lo2 = np.int32(np.iinfo(np.int32).max)
    hi0 = hi1 = hi2 = np.int32(np.iinfo(np.int32).min)
    blocks = flat.shape[0] // BLOCK_VALUES
    for b in range(blocks + 1):
        base = b * BLOCK_VALUES
        count = min(BLOCK_VALUES, flat.shape[0] - base)
        for k in range(count):
            v = np.floor((flat[base + k] - origins[k]) / size_m)
            out[base + k] = np.int32(v) if (v >= -bound) & (v < bound) else unfit
        for k in range(base, base + count, 3):  # the block's cells are still in L1
            lo0, hi0 = min(lo0, out[k]), max(hi0, out[k])
            lo1, hi1 = min(lo1, out[k + 1]), max(hi1, out[k + 1])
            lo2, hi2 = min(lo2, out[k + 2]), max(hi2, out[k + 2])
    bounds[0], bounds[1], bounds[2], bounds[3], bounds[4], bounds[5] = lo0, lo1, lo2, hi0, hi1, hi2


@numba.njit(cache=True, nogil=True)
def _box_cells(cells: NDArrayI32, lo: NDArrayI64, shape: NDArrayI64, local: NDArrayI32) -> None:
    """Fills (N,) `local`, the cell index inside a box of one slab, in int32 arithmetic (it vectorises)."""
    ny, nz = np.int32(shape[1]), np.int32(shape[2])
    first = np.int32((lo[0] * shape[1] + lo[1]) * shape[2] + lo[2])
    for i in range(cells.shape[0]):
        local[i] = (cells[i, 0] * ny + cells[i, 1]) * nz + cells[i, 2] - first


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
def _count_slabs(slab: NDArrayI32, counts: NDArrayI64) -> None:
    """Adds to zeroed (S,) `counts` the points of each slab."""
    for i in range(slab.shape[0]):
        counts[slab[i]] += 1


@numba.njit(cache=True, nogil=True)
def _group_by_slab(
    xyz: NDArrayF64,
    attrs: NDArrayF64,
    slab: NDArrayI32,
    local: NDArrayI32,
    fill: NDArrayI64,
    out_xyz: NDArrayF64,
    out_attrs: NDArrayF64,
    cells: NDArrayI32,
) -> None:
    """Copies points, attributes and cells to their slab's rows, from (S,) `fill` on (input order)."""
    a = attrs.shape[1]
    for i in range(xyz.shape[0]):
        j = fill[slab[i]]
        fill[slab[i]] = j + 1
        cells[j] = local[i]
        for k in range(3):
            out_xyz[j, k] = xyz[i, k]
        for k in range(a):
            out_attrs[j, k] = attrs[i, k]


@numba.njit(cache=True, nogil=True)
def _scan(
    grid: NDArrayI32, x0: int, ny: int, nz: int, corner: NDArrayI64, bits: int, keys: NDArrayI64, base: int
) -> int:
    """Numbers the marked cells of a slab's grid in cell order; returns their count m.

    A marked cell (non-zero) becomes its voxel + 1, an empty one stays 0, and `keys[base + v]` gets
    voxel v's key: its cell x, y, z in `bits` each plus `corner` (the box's lowest cell, offset by
    2^(bits - 1)); `x0` is the slab's first x-cell in the box. No division: the loops walk the cells.
    """
    m, c = 0, 0
    for x in range(grid.shape[0] // (ny * nz)):
        key_x = (x0 + x + corner[0]) << (2 * bits)
        for y in range(ny):
            key_xy = key_x | ((y + corner[1]) << bits)
            for z in range(nz):
                if grid[c]:
                    keys[base + m] = key_xy | (z + corner[2])
                    m += 1
                    grid[c] = m
                c += 1
    return m


@numba.njit(cache=True, nogil=True)
def _number_slabs(
    cells: NDArrayI32,
    starts: NDArrayI64,
    box: NDArrayI64,
    corner: NDArrayI64,
    bits: int,
    first: int,
    step: int,
    voxel: NDArrayI32,
    slab_keys: NDArrayI64,
    per_slab: NDArrayI64,
) -> None:
    """Numbers the voxels of slabs first, first + step, ... in cell order, each slab from 0.

    `box` is (slab width, ny, nz). Fills, for a slab's rows [b, e): `voxel[j]`, the slab's voxel of
    point j; `slab_keys[b + v]`, the key of its voxel v (a slab has at most as many voxels as points);
    `per_slab[s]`, its voxels.
    """
    width, ny, nz = box[0], box[1], box[2]
    grid = np.zeros(width * ny * nz, np.int32)
    for s in range(first, starts.shape[0] - 1, step):
        b, e = starts[s], starts[s + 1]
        for j in range(b, e):
            grid[cells[j]] = 1
        per_slab[s] = _scan(grid, s * width, ny, nz, corner, bits, slab_keys, b)
        for j in range(b, e):
            voxel[j] = grid[cells[j]] - 1
        for j in range(b, e):
            grid[cells[j]] = 0


@numba.njit(cache=True, nogil=True)
def _mark(cells: NDArrayI32, grid: NDArrayI32) -> None:
    """Sets `grid` at the cell of every point (one share of one slab's points, its own grid)."""
    for j in range(cells.shape[0]):
        grid[cells[j]] = 1


@numba.njit(cache=True, nogil=True)
def _number_marked(
    grids: NDArrayI32, ny: int, nz: int, corner: NDArrayI64, bits: int, keys: NDArrayI64
) -> int:
    """Numbers the cells that any of (T, C) `grids` marks (a one-slab box), as `_scan`; returns M.

    `grids[0]` becomes each cell's voxel + 1 (0: empty).
    """
    for t in range(1, grids.shape[0]):
        for c in range(grids.shape[1]):
            grids[0, c] |= grids[t, c]
    return _scan(grids[0], 0, ny, nz, corner, bits, keys, 0)


@numba.njit(cache=True, nogil=True)
def _look_up(cells: NDArrayI32, grid: NDArrayI32, voxel: NDArrayI32) -> None:
    """Fills `voxel` with the voxel of every point's cell (`grid` as `_number_marked` leaves it)."""
    for j in range(cells.shape[0]):
        voxel[j] = grid[cells[j]] - 1


@numba.njit(cache=True, nogil=True)
def _place_voxels(
    starts: NDArrayI64,
    offsets: NDArrayI64,
    first: int,
    step: int,
    voxel: NDArrayI32,
    slab_keys: NDArrayI64,
    keys: NDArrayI64,
) -> None:
    """Turns the slabs' own voxel numbers into the box's.

    Adds each slab's first voxel (`offsets`) to its points' voxels and moves its keys into place.
    """
    for s in range(first, starts.shape[0] - 1, step):
        b, e, o = starts[s], starts[s + 1], offsets[s]
        for j in range(b, e):
            voxel[j] += o
        for v in range(offsets[s + 1] - o):
            keys[o + v] = slab_keys[b + v]


@numba.njit(cache=True, nogil=True)
def _sum(
    values: NDArrayF64, voxel: NDArrayI32, lo: int, hi: int, sums: NDArrayF64, count: NDArrayI64
) -> None:
    """Adds (N, C) `values` into zeroed (M, C) `sums` for the points of voxels lo..hi - 1, each in order.

    Counts them in (M,) `count` too, unless it is empty.
    """
    c, counting = values.shape[1], count.shape[0] > 0
    for j in range(values.shape[0]):
        v = voxel[j]
        if v < lo or v >= hi:
            continue
        for k in range(c):
            sums[v, k] += values[j, k]
        if counting:
            count[v] += 1


_default_threads = 0  # 0: every CPU the process has


def default_threads() -> int:
    """Threads of a pooling call by default: as `set_default_threads` says, else every CPU of the process."""
    return _default_threads or available_cpus()


MAX_THREADS = 256
"""Most threads a pooling call may ask for (each is a pool thread: a typo must not start a million)."""


def check_threads(threads: int) -> int:
    """`threads` if it is a valid request (0: the default; 1..MAX_THREADS), else `InvalidArgument`."""
    if not 0 <= threads <= MAX_THREADS:
        raise InvalidArgument("threads", f"must be in [0, {MAX_THREADS}] (0: every CPU), got {threads}")
    return threads


def set_default_threads(threads: int) -> None:
    """The process's default (0: every CPU it has); `priormap_mapbuilder.threads` sets it once per process."""
    global _default_threads  # noqa: PLW0603  # a process-wide setting, like torch's intra-op pool
    _default_threads = check_threads(threads)


@functools.cache
def _pool(workers: int, pid: int) -> ThreadPoolExecutor:
    """The pool of `workers` threads of process `pid` (kept: a pooling call should not start threads).

    Keyed by the process: a child forked after a call inherits the parent's pool without its threads.
    """
    return ThreadPoolExecutor(workers, thread_name_prefix="voxel-grid")


def _in_parallel(calls: Sequence[Callable[[], Any]]) -> None:
    """Runs the calls (kernels that release the GIL) at once, the first in this thread."""
    if not calls:
        return
    pool = _pool(len(calls) - 1, os.getpid()) if len(calls) > 1 else None
    futures = [pool.submit(call) for call in calls[1:]] if pool is not None else []
    calls[0]()
    for future in futures:
        future.result()


def _shares(n: int, threads: int) -> list[tuple[int, int]]:
    """[lo, hi) ranges that cut n items into at most `threads` parts (none empty unless n is 0)."""
    parts = max(1, min(threads, n))
    edges = [n * p // parts for p in range(parts + 1)]
    return list(itertools.pairwise(edges))


def slab_width(shape: NDArrayI64) -> int:
    """x-cells per slab: as many whole x-slices as fit in `SLAB_CELLS` (at least one)."""
    return max(1, SLAB_CELLS // int(shape[1] * shape[2]))


def point_cells(
    xyz: NDArrayF64, size_m: float, origin_m: NDArrayF64, limit: int, threads: int = 1
) -> tuple[NDArrayI32, NDArrayI64, NDArrayI64]:
    """(N, 3) cells of N > 0 points, the lowest cell and the box shape; `InvalidArgument` if one is unfit."""
    cells = np.empty((len(xyz), 3), np.int32)
    flat, out = np.ascontiguousarray(xyz).ravel(), cells.ravel()
    shares = _shares(len(xyz), threads)
    bounds = np.empty((len(shares), 6), np.int64)
    _in_parallel(
        [
            partial(_cells, flat[3 * a : 3 * b], size_m, origin_m, limit, out[3 * a : 3 * b], bounds[i])
            for i, (a, b) in enumerate(shares)
        ]
    )
    lo, hi = bounds[:, :3].min(axis=0), bounds[:, 3:].max(axis=0)
    if hi.max() >= limit:
        if not np.isfinite(xyz).all():
            raise InvalidArgument("xyz", "a point coordinate is not finite")
        raise InvalidArgument("xyz", f"points span more than {limit * size_m:g} m from the grid origin")
    return cells, lo, hi - lo + 1


def fits(shape: NDArrayI64) -> bool:
    """Whether a box of this shape is pooled on the grid (its y-z plane is not too wide)."""
    return int(shape[1]) * int(shape[2]) <= MAX_PLANE_CELLS


def grid_sums(
    xyz: NDArrayF64,
    attrs: NDArrayF64,
    cells: NDArrayI32,
    lo: NDArrayI64,
    shape: NDArrayI64,
    key_bits: int,
    threads: int = 1,
) -> tuple[NDArrayI64, NDArrayF64, NDArrayF64, NDArrayI64]:
    """(M,) sorted keys, (M, 3) sums of xyz, (M, A) of attributes and (M,) counts of N > 0 points.

    A key holds a voxel's cell x, y, z in `key_bits` each, offset by 2^(key_bits - 1) (`voxel.linear_keys`;
    the cells must lie within that offset, as `point_cells` checks).
    """
    if len(xyz) >= 1 << 31:
        raise InvalidArgument("xyz", f"{len(xyz)} points in one call; pool at most 2^31 - 1 at a time")
    width = slab_width(shape)
    slabs = -(-int(shape[0]) // width)
    xyz, attrs, local, starts = _by_slab(xyz, attrs, cells, lo, shape, width, slabs, threads)
    half = np.int64(1) << (key_bits - 1)
    box = np.array([width, shape[1], shape[2]], np.int64)
    voxel, keys = _number(local, starts, box, lo + half, key_bits, threads)
    xyz_sum, attr_sum, count = _sums(xyz, attrs, voxel, len(keys), threads)
    return keys, xyz_sum, attr_sum, count


def _sums(
    xyz: NDArrayF64, attrs: NDArrayF64, voxel: NDArrayI32, m: int, threads: int
) -> tuple[NDArrayF64, NDArrayF64, NDArrayI64]:
    """(M, 3) and (M, A) sums of the voxels' positions and attributes, (M,) their points.

    Positions and attributes are summed by different threads into separate arrays (each thread streams
    only its own columns), each cut into voxel ranges when there are more threads than the two.
    """
    xyz_sum, attr_sum, count = np.zeros((m, 3)), np.zeros((m, attrs.shape[1])), np.zeros(m, np.int64)
    no_count = np.zeros(0, np.int64)
    units = [(xyz, xyz_sum, count)] + ([(attrs, attr_sum, no_count)] if attrs.shape[1] else [])
    ranges = _shares(m, max(1, threads // len(units)))
    calls = [
        partial(_sum, values, voxel, a, b, sums, counts) for values, sums, counts in units for a, b in ranges
    ]
    _in_parallel(calls)
    return xyz_sum, attr_sum, count


def _by_slab(
    xyz: NDArrayF64,
    attrs: NDArrayF64,
    cells: NDArrayI32,
    lo: NDArrayI64,
    shape: NDArrayI64,
    width: int,
    slabs: int,
    threads: int,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayI32, NDArrayI64]:
    """The points, attributes and slab cells grouped by slab (input order inside), and (S + 1,) slab starts.

    One slab: the inputs themselves. Each share of the input is copied to the rows counted for it (the
    shares before it first, inside every slab), so the order does not depend on the threads.
    """
    n = len(xyz)
    shares = _shares(n, threads)
    local = np.empty(n, np.int32)
    if slabs == 1:  # the whole box in one cache-sized grid: no copy
        _in_parallel([partial(_box_cells, cells[a:b], lo, shape, local[a:b]) for a, b in shares])
        return xyz, attrs, local, np.array([0, n], np.int64)
    slab = np.empty(n, np.int32)
    _in_parallel(
        [partial(_slab_cells, cells[a:b], lo, shape, width, slab[a:b], local[a:b]) for a, b in shares]
    )
    counts = np.zeros((len(shares), slabs), np.int64)
    _in_parallel([partial(_count_slabs, slab[a:b], counts[i]) for i, (a, b) in enumerate(shares)])
    starts = np.zeros(slabs + 1, np.int64)
    np.cumsum(counts.sum(axis=0), out=starts[1:])
    fills = starts[:-1] + np.cumsum(counts, axis=0) - counts  # (T, S) first row of share i in slab s
    out_xyz, out_attrs, grouped = np.empty_like(xyz), np.empty_like(attrs), np.empty(n, np.int32)
    _in_parallel(
        [
            partial(
                _group_by_slab,
                xyz[a:b],
                attrs[a:b],
                slab[a:b],
                local[a:b],
                fills[i],
                out_xyz,
                out_attrs,
                grouped,
            )
            for i, (a, b) in enumerate(shares)
        ]
    )
    return out_xyz, out_attrs, grouped, starts


def _number(
    local: NDArrayI32, starts: NDArrayI64, box: NDArrayI64, corner: NDArrayI64, bits: int, threads: int
) -> tuple[NDArrayI32, NDArrayI64]:
    """Numbers the voxels in cell order, slab after slab: (N,) each point's voxel, (M,) each voxel's key.

    `box`: (slab width, ny, nz); `corner`: the box's lowest cell plus the keys' offset. Thread t takes
    slabs t, t + T, ...
    """
    n, slabs = len(local), len(starts) - 1
    if slabs == 1 and threads > 1:
        return _number_one_slab(local, box, corner, bits, threads)
    step = max(1, min(threads, slabs))
    voxel, slab_keys, per_slab = np.empty(n, np.int32), np.empty(n, np.int64), np.zeros(slabs, np.int64)
    _in_parallel(
        [
            partial(_number_slabs, local, starts, box, corner, bits, t, step, voxel, slab_keys, per_slab)
            for t in range(step)
        ]
    )
    offsets = np.zeros(slabs + 1, np.int64)
    np.cumsum(per_slab, out=offsets[1:])
    keys = np.empty(int(offsets[-1]), np.int64)
    _in_parallel(
        [partial(_place_voxels, starts, offsets, t, step, voxel, slab_keys, keys) for t in range(step)]
    )
    return voxel, keys


def _number_one_slab(
    local: NDArrayI32, box: NDArrayI64, corner: NDArrayI64, bits: int, threads: int
) -> tuple[NDArrayI32, NDArrayI64]:
    """`_number` for a box of one slab: each share of the points marks its own grid, then one scan."""
    shares = _shares(len(local), threads)
    slab_cells = int(box.prod())
    grids = np.zeros((len(shares), slab_cells), np.int32)
    _in_parallel([partial(_mark, local[a:b], grids[i]) for i, (a, b) in enumerate(shares)])
    keys = np.empty(min(len(local), slab_cells), np.int64)
    m = _number_marked(grids, int(box[1]), int(box[2]), corner, bits, keys)
    voxel = np.empty(len(local), np.int32)
    _in_parallel([partial(_look_up, local[a:b], grids[0], voxel[a:b]) for a, b in shares])
    return voxel, keys[:m]
