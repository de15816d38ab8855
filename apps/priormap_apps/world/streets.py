"""The street grid's parts: lane, parking, sidewalk and crossing sizes, one street, and an id counter.

All lengths in metres, in the city frame (z up, the ground at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from priormap.typing import NDArrayF64

LANE_WIDTH_M = 3.5
PARKING_WIDTH_M = 2.5
SIDEWALK_WIDTH_M = 3.5
CROSSWALK_LENGTH_M = 3.0


@dataclass(frozen=True)
class Street:
    """A straight street spanning the grid.

    Attributes:
        axis: 0 if it runs along x (fixed y = `coord_m`), 1 if it runs along y (fixed x = `coord_m`).
        coord_m: position of its centre line across its axis.
        lanes_per_dir: travel lanes in each direction.
        start_m: along-axis coordinate of its first crossing.
        end_m: along-axis coordinate of its last crossing.
    """

    axis: int
    coord_m: float
    lanes_per_dir: int
    start_m: float
    end_m: float

    @property
    def half_width_m(self) -> float:
        """Centre line to curb."""
        return self.lanes_per_dir * LANE_WIDTH_M + PARKING_WIDTH_M

    def right_sign(self, direction: int) -> float:
        """Sign of the across coordinate on the right of travel in `direction` (+1 or -1 along the axis)."""
        return float(-direction if self.axis == 0 else direction)

    def to_xy(self, along_m: NDArrayF64 | float, across_m: NDArrayF64 | float) -> NDArrayF64:
        """City (x, y) of points given by (along, across) coordinates of this street; (..., 2)."""
        along = np.asarray(along_m, dtype=np.float64)
        across = np.asarray(across_m, dtype=np.float64) + self.coord_m
        along, across = np.broadcast_arrays(along, across)
        if self.axis == 0:
            return np.stack([along, across], axis=-1)
        return np.stack([across, along], axis=-1)

    def unit(self, direction: int) -> NDArrayF64:
        """City-frame unit vector of travel in `direction`."""
        e = np.zeros(2)
        e[self.axis] = direction
        return e


def crossings(st: Street, others: tuple[Street, ...]) -> list[tuple[float, float]]:
    """(along coordinate, half width) of the streets crossing `st`, in order."""
    return [(o.coord_m, o.half_width_m) for o in others]


class IdGen:
    """Consecutive ids after `start`: each call returns the next, `next` the last one returned."""

    def __init__(self, start: int) -> None:
        self.next = start

    def __call__(self) -> int:
        """The next id."""
        self.next += 1
        return self.next
