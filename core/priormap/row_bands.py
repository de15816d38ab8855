"""The row order of a stored layer, and crops of a layer to a query square as row segments.

A layer's rows are stored in ten bands of y, 5 m each from the tile's lower edge, and sorted by x inside
each band (stably). A square then cuts a layer into, per band, one contiguous run of x: every band that
the square covers in y is a plain slice, and only the (at most two) bands its edges cut need a mask.
Band b holds the rows with y0 + 5 b <= y < y0 + 5 (b + 1), compared exactly in float64, y0 = 50 ty.

The band starts (11 row indices: each band's first row and the end) live in the layer's manifest entry.
Layers written before bands existed have none: their rows are sorted by x alone (one band), which the
crop reads as before. Both are crops of the same rows; only the order of a layer's rows differs.

Notation: N rows of a layer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from priormap.typing import NDArrayAny, NDArrayBool, NDArrayF32, NDArrayI64

TILE_M = 50.0
BAND_M = 5.0
BANDS = 10


def band_edges(ty: int) -> NDArrayAny:
    """(11,) float64 y of the band boundaries of tile row `ty` (exact multiples of 5 m)."""
    return ty * TILE_M + BAND_M * np.arange(BANDS + 1, dtype=np.float64)


def band_of_rows(y: NDArrayAny, ty: int) -> NDArrayI64:
    """(N,) band of every row, 0..9 (points of the tile; others clip to the first or last band)."""
    inner = band_edges(ty)[1:-1]
    return np.searchsorted(inner, np.asarray(y, np.float64), side="right").astype(np.int64)


def stored_order(xyz_city: NDArrayF32, ty: int) -> NDArrayI64:
    """(N,) the permutation that puts rows in stored order: by band, then by x (stable)."""
    return np.lexsort((xyz_city[:, 0], band_of_rows(xyz_city[:, 1], ty))).astype(np.int64)


def band_starts(xyz_city: NDArrayF32, ty: int) -> tuple[int, ...]:
    """The 11 band starts of rows already in stored order (what the manifest records)."""
    bands = band_of_rows(xyz_city[:, 1], ty)
    return tuple(int(v) for v in np.searchsorted(bands, np.arange(BANDS + 1), side="left"))


def is_stored_order(xyz_city: NDArrayF32, ty: int) -> bool:
    """Whether the rows are in band order and sorted by x inside each band."""
    bands = band_of_rows(xyz_city[:, 1], ty)
    if np.any(np.diff(bands) < 0):
        return False
    x = xyz_city[:, 0]
    same_band = bands[1:] == bands[:-1]
    return not bool(np.any(same_band & (x[1:] < x[:-1])))


def kept_band_starts(starts: Sequence[int], keep: NDArrayBool) -> tuple[int, ...]:
    """The band starts of the rows that a mask keeps (stored order is kept by any subset)."""
    if not starts:
        return ()
    kept_before = np.concatenate([[0], np.cumsum(keep, dtype=np.int64)])
    return tuple(int(kept_before[s]) for s in starts)


@dataclass(frozen=True)
class Crop:
    """The rows of a layer inside a query square: row segments [start, stop), each with an optional mask.

    A mask runs over its segment's rows (None: all of them); `count` is the rows kept in all.
    """

    segments: tuple[tuple[int, int, NDArrayBool | None], ...]
    count: int


EMPTY = Crop((), 0)


def crop_rows(
    xyz_city: NDArrayF32,
    bbox: tuple[float, float, float, float],
    starts: Sequence[int],
    ty: int,
    cx: float,
    cy: float,
    r: float,
) -> Crop:
    """Rows of a layer inside the L-infinity square of half-size r around (cx, cy).

    Args:
        xyz_city: the layer's (N, 3) positions in stored order.
        bbox: its (x_min, y_min, x_max, y_max).
        starts: its band starts, or () for a layer sorted by x alone.
        ty: its tile row.
        cx: the square's centre x in the city frame, metres.
        cy: and its y.
        r: its half-size, metres.
    """
    x0, y0, x1, y1 = bbox
    x_inside = abs(x0 - cx) <= r and abs(x1 - cx) <= r
    y_inside = abs(y0 - cy) <= r and abs(y1 - cy) <= r
    bounds = None if x_inside else _x_bounds(cx, r)
    if not starts:
        run = _crop_run(xyz_city, 0, len(xyz_city), bounds, y_inside, cx, cy, r)
        return EMPTY if run is None else Crop((run[:3],), run[3])
    edges = band_edges(ty).tolist()  # Python floats: the same float64 tests without numpy's call cost
    segments: list[tuple[int, int, NDArrayBool | None]] = []
    count = 0
    for band in range(BANDS):
        lo_y, hi_y = edges[band], edges[band + 1]
        begin, end = starts[band], starts[band + 1]
        # The tests are the mask's own float64 test |y - cy| <= r at the band's edges; it is monotone in
        # y, so a band judged outside (inside) holds no row the mask would keep (drop).
        if begin == end or hi_y - cy < -r or lo_y - cy > r:
            continue
        band_inside = y_inside or (abs(lo_y - cy) <= r and abs(hi_y - cy) <= r)
        run = _crop_run(xyz_city, begin, end, bounds, band_inside, cx, cy, r)
        if run is not None:
            segments.append(run[:3])
            count += run[3]
    return Crop(tuple(segments), count)


def _x_bounds(cx: float, r: float) -> NDArrayF32:
    """(4,) float32 x beyond which rows are surely out, surely in, surely in, surely out of |x - cx| <= r.

    The margin exceeds the float32 rounding of the bounds at any coordinate of the map.
    """
    margin = 1e-3 * max(1.0, r) + 4.0 * float(np.spacing(np.float32(abs(cx) + r)))
    bounds = np.array([cx - r - margin, cx - r + margin, cx + r - margin, cx + r + margin], np.float32)
    bounds[3] = np.nextafter(bounds[3], np.float32(np.inf))  # x < next float above: x <= the bound
    return bounds


def _x_run(x: NDArrayF32, bounds: NDArrayF32, cx: float, r: float) -> tuple[int, int] | None:
    """[start, stop) of the sorted x that pass the exact float64 test |x - cx| <= r (None: none pass).

    The test is monotone in x (rounding is monotone), so the passing rows form one run. Binary search
    against `_x_bounds` finds the rows surely in and surely out; only the rows in the two margins are
    tested exactly.
    """
    lo_out, lo_in, hi_in, hi_out = np.searchsorted(x, bounds, side="left").tolist()
    if lo_in >= hi_in:  # no row surely inside: test the whole window
        passing = np.flatnonzero(np.abs(x[lo_out:hi_out].astype(np.float64) - cx) <= r)
        return None if passing.size == 0 else (lo_out + int(passing[0]), lo_out + int(passing[-1]) + 1)
    # The margins hold a few rows: Python floats are the same float64 test, without numpy's call cost.
    head = x[lo_out:lo_in].tolist()
    start = next((lo_out + k for k, v in enumerate(head) if abs(v - cx) <= r), lo_in)
    tail = x[hi_in:hi_out].tolist()
    stop = next((hi_in + k + 1 for k in range(len(tail) - 1, -1, -1) if abs(tail[k] - cx) <= r), hi_in)
    return start, stop


def _crop_run(
    xyz_city: NDArrayF32,
    begin: int,
    end: int,
    bounds: NDArrayF32 | None,
    y_inside: bool,
    cx: float,
    cy: float,
    r: float,
) -> tuple[int, int, NDArrayBool | None, int] | None:
    """The rows of [begin, end), sorted by x, inside the square: (start, stop, mask, count), None if none.

    `bounds` are the square's `_x_bounds`, or None where every row lies inside it in x.
    """
    start, stop = begin, end
    if bounds is not None:
        run = _x_run(xyz_city[begin:end, 0], bounds, cx, r)
        if run is None:
            return None
        start, stop = begin + run[0], begin + run[1]
    if y_inside:
        return start, stop, None, stop - start
    mask = np.abs(xyz_city[start:stop, 1].astype(np.float64) - cy) <= r
    count = int(np.count_nonzero(mask))
    if count == 0:
        return None
    return start, stop, None if count == stop - start else mask, count
