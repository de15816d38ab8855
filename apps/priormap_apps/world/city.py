"""Procedural city layout: a grid street network, its AV2 vector map, ground raster and static objects.

Streets run along x (at fixed y) and along y (at fixed x), each with 1 or 2 lanes per direction
(right-hand traffic), a parking strip at each curb, sidewalks and building lots. All lengths in metres,
the city frame has z up and the ground at z = 0. The parts: streets and their sizes in `streets.py`, the
vector map in `vector_map.py`, what stands along the streets in `blocks.py`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayU8
from priormap_apps.world import scene
from priormap_apps.world.blocks import StaticObject, populate_blocks
from priormap_apps.world.scene import BoxBuilder, BoxSet
from priormap_apps.world.streets import (
    CROSSWALK_LENGTH_M,
    LANE_WIDTH_M,
    PARKING_WIDTH_M,
    Street,
    crossings,
)
from priormap_apps.world.vector_map import build_vector_map

MARGIN_M = 45.0
RASTER_RES_M = 0.05
DASH_LENGTH_M = 3.0
DASH_PERIOD_M = 9.0


@dataclass(frozen=True)
class CityConfig:
    """Parameters of the street grid.

    Attributes:
        num_x_streets: streets running along y (at fixed x), >= 2.
        num_y_streets: streets running along x (at fixed y), >= 2.
        min_block_m: smallest distance between neighbouring parallel streets.
        max_block_m: largest distance between neighbouring parallel streets.
    """

    num_x_streets: int = 4
    num_y_streets: int = 4
    min_block_m: float = 60.0
    max_block_m: float = 90.0

    def __post_init__(self) -> None:
        if not 2 <= self.num_x_streets <= 12 or not 2 <= self.num_y_streets <= 12:
            raise InvalidArgument("streets", "the grid needs 2..12 streets in each direction")
        if not 40.0 <= self.min_block_m <= self.max_block_m:
            raise InvalidArgument("block_m", "need 40 <= min_block_m <= max_block_m")


@dataclass(frozen=True, eq=False)
class GroundRaster:
    """Ground material per `res_m` cell; cell (r, c) covers x0 + c*res .. , y0 + r*res .. .

    Attributes:
        materials: (H, W) uint8 `GM_*` values.
        x0_m: x of the raster's left edge.
        y0_m: y of the raster's bottom edge.
        res_m: cell size.
    """

    materials: NDArrayU8
    x0_m: float
    y0_m: float
    res_m: float

    def lookup(self, x_m: NDArrayF64, y_m: NDArrayF64) -> NDArrayU8:
        """Material at city points; terrain outside the raster."""
        c = np.floor((x_m - self.x0_m) / self.res_m).astype(np.int64)
        r = np.floor((y_m - self.y0_m) / self.res_m).astype(np.int64)
        h, w = self.materials.shape
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        out = np.full(x_m.shape, scene.GM_TERRAIN, dtype=np.uint8)
        out[inside] = self.materials[r[inside], c[inside]]
        return out


@dataclass(frozen=True, eq=False)
class City:
    """The static world shared by every log.

    Attributes:
        x_streets: streets running along y, by increasing x.
        y_streets: streets running along x, by increasing y.
        bounds_m: (x_min, y_min, x_max, y_max) of the modelled area.
        ground: ground material raster.
        boxes: all static boxes.
        static_objects: the annotated ones among them.
        vector_map: AV2 `log_map_archive` JSON content.
        parking_slots: (S, 3) x, y, yaw of kerbside parking slots.
    """

    x_streets: tuple[Street, ...]
    y_streets: tuple[Street, ...]
    bounds_m: tuple[float, float, float, float]
    ground: GroundRaster
    boxes: BoxSet
    static_objects: tuple[StaticObject, ...]
    vector_map: dict[str, Any] = field(repr=False)
    parking_slots: NDArrayF64 = field(repr=False)

    @property
    def streets(self) -> tuple[Street, ...]:
        """All streets."""
        return self.y_streets + self.x_streets

    def node_xy(self, i: int, j: int) -> NDArrayF64:
        """Centre of the crossing of x-street `i` and y-street `j`."""
        return np.array([self.x_streets[i].coord_m, self.y_streets[j].coord_m])


class _Painter:
    """Fills axis-aligned rectangles of the ground raster."""

    def __init__(self, bounds_m: tuple[float, float, float, float]) -> None:
        x0, y0, x1, y1 = bounds_m
        self.x0, self.y0 = x0, y0
        w = math.ceil((x1 - x0) / RASTER_RES_M)
        h = math.ceil((y1 - y0) / RASTER_RES_M)
        self.raster = np.full((h, w), scene.GM_TERRAIN, dtype=np.uint8)

    def rect(self, xa: float, xb: float, ya: float, yb: float, material: int) -> None:
        c0 = max(0, round((min(xa, xb) - self.x0) / RASTER_RES_M))
        c1 = max(0, round((max(xa, xb) - self.x0) / RASTER_RES_M))
        r0 = max(0, round((min(ya, yb) - self.y0) / RASTER_RES_M))
        r1 = max(0, round((max(ya, yb) - self.y0) / RASTER_RES_M))
        self.raster[r0:r1, c0:c1] = material

    def street_rect(self, st: Street, a0: float, a1: float, c0: float, c1: float, material: int) -> None:
        """Fill along [a0, a1] x across [c0, c1] of a street."""
        p0 = st.to_xy(a0, c0)
        p1 = st.to_xy(a1, c1)
        self.rect(float(p0[0]), float(p1[0]), float(p0[1]), float(p1[1]), material)


def _make_streets(cfg: CityConfig, rng: np.random.Generator) -> tuple[tuple[Street, ...], tuple[Street, ...]]:
    xs = np.concatenate(
        [[0.0], np.cumsum(rng.uniform(cfg.min_block_m, cfg.max_block_m, cfg.num_x_streets - 1))]
    )
    ys = np.concatenate(
        [[0.0], np.cumsum(rng.uniform(cfg.min_block_m, cfg.max_block_m, cfg.num_y_streets - 1))]
    )
    x_lanes = rng.integers(1, 3, cfg.num_x_streets)
    y_lanes = rng.integers(1, 3, cfg.num_y_streets)
    x_streets = tuple(
        Street(1, float(x), int(n), float(ys[0]), float(ys[-1])) for x, n in zip(xs, x_lanes, strict=True)
    )
    y_streets = tuple(
        Street(0, float(y), int(n), float(xs[0]), float(xs[-1])) for y, n in zip(ys, y_lanes, strict=True)
    )
    return x_streets, y_streets


def _paint_street(p: _Painter, st: Street, spans: list[tuple[float, float]]) -> None:
    hw = st.half_width_m
    p.street_rect(st, st.start_m - hw, st.end_m + hw, -hw, hw, scene.GM_ASPHALT)
    for (a_prev, w_prev), (a_next, w_next) in itertools.pairwise(spans):
        s0, s1 = a_prev + w_prev, a_next - w_next
        # Continental crossings at both ends: stripes parallel to traffic.
        for cs in (s0, s1 - CROSSWALK_LENGTH_M):
            c = -hw + 0.4
            while c + 0.6 <= hw - 0.2:
                p.street_rect(st, cs, cs + CROSSWALK_LENGTH_M, c, c + 0.6, scene.GM_CROSSWALK)
                c += 1.2
        m0, m1 = s0 + CROSSWALK_LENGTH_M + 0.5, s1 - CROSSWALK_LENGTH_M - 0.5
        if m1 <= m0:
            continue
        n = st.lanes_per_dir
        if n >= 2:
            for off in (-0.1, 0.1):
                p.street_rect(st, m0, m1, off - 0.06, off + 0.06, scene.GM_PAINT_YELLOW)
        dash_starts = np.arange(m0, m1 - DASH_LENGTH_M + 1e-6, DASH_PERIOD_M)
        for d0 in dash_starts:
            if n == 1:
                p.street_rect(st, d0, d0 + DASH_LENGTH_M, -0.06, 0.06, scene.GM_PAINT_YELLOW)
            for j in range(1, n):
                for sign in (-1.0, 1.0):
                    c = sign * j * LANE_WIDTH_M
                    p.street_rect(st, d0, d0 + DASH_LENGTH_M, c - 0.06, c + 0.06, scene.GM_PAINT_WHITE)
        for sign in (-1.0, 1.0):
            c = sign * n * LANE_WIDTH_M
            p.street_rect(st, m0, m1, c - 0.075, c + 0.075, scene.GM_PAINT_WHITE)


def _parking_slots(x_streets: tuple[Street, ...], y_streets: tuple[Street, ...]) -> NDArrayF64:
    slots = []
    for streets, others in ((y_streets, x_streets), (x_streets, y_streets)):
        for st in streets:
            cr = crossings(st, others)
            for k in range(len(cr) - 1):
                s0 = cr[k][0] + cr[k][1] + CROSSWALK_LENGTH_M + 3.0
                s1 = cr[k + 1][0] - cr[k + 1][1] - CROSSWALK_LENGTH_M - 3.0
                for direction in (1, -1):
                    rs = st.right_sign(direction)
                    across = rs * (st.lanes_per_dir * LANE_WIDTH_M + PARKING_WIDTH_M / 2)
                    u = st.unit(direction)
                    yaw = math.atan2(u[1], u[0])
                    for a in np.arange(s0 + 3.25, s1 - 3.25, 6.5):
                        xy = st.to_xy(float(a), across)
                        slots.append((float(xy[0]), float(xy[1]), yaw))
    return np.array(slots, dtype=np.float64).reshape(-1, 3)


def build_city(cfg: CityConfig, seed: int) -> City:
    """Generate the static city for `seed`.

    Args:
        cfg: grid parameters.
        seed: world seed; the same seed gives the same city.

    Returns:
        The city.
    """
    rng = np.random.default_rng([seed, 1])
    x_streets, y_streets = _make_streets(cfg, rng)
    bounds = (
        x_streets[0].coord_m - MARGIN_M,
        y_streets[0].coord_m - MARGIN_M,
        x_streets[-1].coord_m + MARGIN_M,
        y_streets[-1].coord_m + MARGIN_M,
    )
    painter = _Painter(bounds)
    boxes = BoxBuilder()
    statics: list[StaticObject] = []
    populate_blocks(painter.rect, (x_streets, y_streets), bounds, rng, boxes, statics)
    for st in y_streets:
        _paint_street(painter, st, crossings(st, x_streets))
    for st in x_streets:
        _paint_street(painter, st, crossings(st, y_streets))
    # Intersections are plain asphalt (paint of the crossing street must not run through them).
    for xs in x_streets:
        for ys in y_streets:
            painter.rect(
                xs.coord_m - xs.half_width_m,
                xs.coord_m + xs.half_width_m,
                ys.coord_m - ys.half_width_m,
                ys.coord_m + ys.half_width_m,
                scene.GM_ASPHALT,
            )
    ground = GroundRaster(painter.raster, bounds[0], bounds[1], RASTER_RES_M)
    return City(
        x_streets=x_streets,
        y_streets=y_streets,
        bounds_m=bounds,
        ground=ground,
        boxes=boxes.build(),
        static_objects=tuple(statics),
        vector_map=build_vector_map(x_streets, y_streets),
        parking_slots=_parking_slots(x_streets, y_streets),
    )
