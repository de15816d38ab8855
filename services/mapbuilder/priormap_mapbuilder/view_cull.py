"""Which points a view may see: points binned in square ground cells, culled by the view's footprint.

Change detection projects the whole prior into every view of a new drive; a view sees a sector of
what lies within its reach, so projecting every point in reach spends most of the time on points
behind or beside the camera. A pinhole frustum, seen from above, is the wedge spanned by the ground
directions of its four corner rays; a cell whose disc (centre, half-diagonal) misses that wedge holds
no point the view can see. The cull only drops points that the projection would drop: results are
those of projecting every point in reach, in another order.
"""

from __future__ import annotations

import math

import numpy as np

from priormap.geometry import SE3, PinholeIntrinsics
from priormap.typing import NDArrayF64, NDArrayI64

CELL_M = 4.0
"""Edge of the ground cells: small enough to follow a wedge, large enough to hold many points."""

_ANGLE_EPS = 1e-6


def view_wedge(cam_T_city: SE3, intrinsics: PinholeIntrinsics) -> tuple[float, float] | None:
    """(first azimuth, span) in radians of the view's footprint on the ground plane, counter-clockwise.

    None where the footprint is no wedge under 180 degrees (a corner ray near vertical, or a view wide
    enough to see behind itself): such a view is not culled.
    """
    w, h = intrinsics.width_px, intrinsics.height_px
    corners = np.array([[u, v] for u in (0.0, w) for v in (0.0, h)])
    rays = np.stack(
        [
            (corners[:, 0] - intrinsics.cx_px) / intrinsics.fx_px,
            (corners[:, 1] - intrinsics.cy_px) / intrinsics.fy_px,
            np.ones(4),
        ],
        axis=1,
    )
    ground = rays @ cam_T_city.rotation  # rows: R^T ray, each ray in the city frame
    if (np.hypot(ground[:, 0], ground[:, 1]) < 1e-3 * np.linalg.norm(ground, axis=1)).any():
        return None
    az = np.sort(np.arctan2(ground[:, 1], ground[:, 0]))
    gaps = np.diff(np.concatenate([az, az[:1] + 2 * math.pi]))
    widest = int(np.argmax(gaps))  # the wedge is the circle less its widest gap between corner rays
    span = 2 * math.pi - float(gaps[widest])
    if span >= math.pi:
        return None
    return float(az[(widest + 1) % 4]), span


class PointCells:
    """Points (N, 3) binned by ground cell, sorted so each cell's points are one run."""

    def __init__(self, xyz: NDArrayF64, cell_m: float = CELL_M) -> None:
        self.xyz, self.cell_m = xyz, cell_m
        keys = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
        self.order = np.lexsort((keys[:, 1], keys[:, 0]))
        sorted_keys = keys[self.order]
        edges = np.flatnonzero((np.diff(sorted_keys, axis=0) != 0).any(axis=1)) + 1
        self.starts = np.concatenate([[0], edges]).astype(np.int64) if len(xyz) else np.zeros(0, np.int64)
        self.ends = np.concatenate([edges, [len(xyz)]]).astype(np.int64) if len(xyz) else self.starts
        self.cells = sorted_keys[self.starts] if len(xyz) else np.zeros((0, 2), np.int64)

    def in_view(self, cam_T_city: SE3, intrinsics: PinholeIntrinsics, reach_m: float) -> NDArrayI64:
        """Indices of the points within `reach_m` of the camera in x and y that its frustum may hold.

        The reach is a square: x in [cx - r, cx + r), |y - cy| <= r.
        """
        centre = cam_T_city.inverse().translation
        cells = self._cells_in_reach(centre, reach_m)
        wedge = view_wedge(cam_T_city, intrinsics)
        if wedge is not None and len(cells):
            cells = cells[self._meets_wedge(cells, centre, wedge)]
        idx = self._points_of(cells)
        x, y = self.xyz[idx, 0], self.xyz[idx, 1]
        near = (x >= centre[0] - reach_m) & (x < centre[0] + reach_m) & (np.abs(y - centre[1]) <= reach_m)
        out: NDArrayI64 = idx[near]
        return out

    def _cells_in_reach(self, centre: NDArrayF64, reach_m: float) -> NDArrayI64:
        """Positions (into `cells`) of the occupied cells that overlap the reach square."""
        lo_x, hi_x = (
            math.floor((centre[0] - reach_m) / self.cell_m),
            math.floor((centre[0] + reach_m) / self.cell_m),
        )
        lo = int(np.searchsorted(self.cells[:, 0], lo_x, side="left"))
        hi = int(np.searchsorted(self.cells[:, 0], hi_x, side="right"))
        lo_y, hi_y = (
            math.floor((centre[1] - reach_m) / self.cell_m),
            math.floor((centre[1] + reach_m) / self.cell_m),
        )
        y = self.cells[lo:hi, 1]
        found: NDArrayI64 = lo + np.flatnonzero((y >= lo_y) & (y <= hi_y))
        return found

    def _meets_wedge(self, cells: NDArrayI64, centre: NDArrayF64, wedge: tuple[float, float]) -> np.ndarray:
        """Per cell, whether its disc (centre, half-diagonal) reaches into the wedge from `centre`."""
        first, span = wedge
        mid = (self.cells[cells] + 0.5) * self.cell_m - centre[:2]
        dist = np.hypot(mid[:, 0], mid[:, 1])
        radius = self.cell_m * math.sqrt(0.5)
        delta = np.mod(np.arctan2(mid[:, 1], mid[:, 0]) - first, 2 * math.pi)
        outside = np.where(delta <= span, 0.0, np.minimum(delta - span, 2 * math.pi - delta))
        slack = np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0))
        meets: np.ndarray = (dist <= radius) | (outside <= slack + _ANGLE_EPS)
        return meets

    def _points_of(self, cells: NDArrayI64) -> NDArrayI64:
        """The point indices of `cells`, cell after cell."""
        starts, lengths = self.starts[cells], self.ends[cells] - self.starts[cells]
        total = int(lengths.sum())
        offsets = np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
        idx: NDArrayI64 = self.order[np.arange(total) + offsets]
        return idx
