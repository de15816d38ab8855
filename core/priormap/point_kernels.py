"""Compiled loops over point rows (numba): the float32 rigid transform, alone or fused with a crop.

Each output coordinate is `geometry.transform_points_f32`'s documented arithmetic, operation by operation:
`((R[i,0]*x + R[i,1]*y) + R[i,2]*z) + t[i]` in float64, rounded to float32. numba compiles without fast
math (no fused multiply-add, no reassociation), so the results are bitwise those of the elementwise numpy
form (tests). Where the numpy form needed several passes over float64 scratch, a row here is read once
and written once.

The modules that call these import this one on first use: numba costs about half a second to import, which
a process that never moves a point (a CLI command, a client that only lists tiles) should not pay.

Notation: N rows of the source, K rows written.
"""

from __future__ import annotations

import numba
import numpy as np

from priormap.typing import NDArrayAny, NDArrayBool, NDArrayF32

NO_MASK: NDArrayBool = np.zeros(0, dtype=np.bool_)
"""The mask argument of a segment whose rows are all kept."""


@numba.njit(cache=True, nogil=True)
def gather_transform(
    points: NDArrayF32,
    start: int,
    stop: int,
    mask: NDArrayBool,
    rotation: NDArrayAny,
    translation: NDArrayAny,
    out: NDArrayF32,
    row: int,
) -> int:
    """Writes the transform of rows [start, stop) of `points` (those `mask` keeps) into `out` from `row` on.

    Args:
        points: (3N,) float32, the rows' x, y, z in order (a contiguous (N, 3) array, flattened).
        start: the segment's first row.
        stop: one past its last row.
        mask: (stop - start,) the rows to keep, or empty (`NO_MASK`): every row.
        rotation: (3, 3) float64 R.
        translation: (3,) float64 t.
        out: (3K,) float32, flattened like `points`; it may be `points` itself when `row` = `start` and
            there is no mask (each row is read before it is written).
        row: the first row of `out` to write.

    Returns:
        The row after the last one written.
    """
    r00, r01, r02 = rotation[0, 0], rotation[0, 1], rotation[0, 2]
    r10, r11, r12 = rotation[1, 0], rotation[1, 1], rotation[1, 2]
    r20, r21, r22 = rotation[2, 0], rotation[2, 1], rotation[2, 2]
    t0, t1, t2 = translation[0], translation[1], translation[2]
    if mask.shape[0] == 0:  # every row: the output offset follows the input's, and the loop vectorises
        src, dst = points[3 * start : 3 * stop], out[3 * row : 3 * (row + stop - start)]
        for i in range(0, src.shape[0], 3):
            x, y, z = np.float64(src[i]), np.float64(src[i + 1]), np.float64(src[i + 2])
            dst[i] = np.float32(((r00 * x + r01 * y) + r02 * z) + t0)
            dst[i + 1] = np.float32(((r10 * x + r11 * y) + r12 * z) + t1)
            dst[i + 2] = np.float32(((r20 * x + r21 * y) + r22 * z) + t2)
        return row + stop - start
    o = 3 * row
    for k in range(start, stop):
        if mask[k - start]:
            i = 3 * k
            x, y, z = np.float64(points[i]), np.float64(points[i + 1]), np.float64(points[i + 2])
            out[o] = np.float32(((r00 * x + r01 * y) + r02 * z) + t0)
            out[o + 1] = np.float32(((r10 * x + r11 * y) + r12 * z) + t1)
            out[o + 2] = np.float32(((r20 * x + r21 * y) + r22 * z) + t2)
            o += 3
    return o // 3
