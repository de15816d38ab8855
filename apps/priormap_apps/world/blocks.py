"""The city blocks along the streets: sidewalks, curbs, buildings, trees, poles, signs and bollards."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from priormap.typing import NDArrayF64
from priormap_apps.world import scene
from priormap_apps.world.scene import BoxBuilder
from priormap_apps.world.streets import SIDEWALK_WIDTH_M, IdGen, Street

CURB_WIDTH_M = 0.25
CURB_HEIGHT_M = 0.15
CURB_PIECE_M = 4.0

FillRect = Callable[[float, float, float, float, int], None]
"""Fills the ground raster over [xa, xb] x [ya, yb] with a `GM_*` material."""


@dataclass(frozen=True)
class StaticObject:
    """An annotated static object (AV2 category) of the city.

    Attributes:
        key: stable name, used to derive its track uuid.
        category: AV2 category, e.g. `STOP_SIGN`.
        center_m: (x, y, z) of the cuboid centre.
        size_m: (length, width, height).
        yaw_rad: heading.
    """

    key: str
    category: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float


_FACADE_COLORS = (
    (0.62, 0.55, 0.48),
    (0.70, 0.68, 0.62),
    (0.55, 0.33, 0.28),
    (0.80, 0.76, 0.66),
    (0.45, 0.47, 0.52),
    (0.66, 0.60, 0.40),
    (0.35, 0.38, 0.36),
)


def _intervals(streets: tuple[Street, ...], lo: float, hi: float) -> list[tuple[float, float, bool, bool]]:
    """Block intervals across a set of parallel streets: (start, end, road before, road after)."""
    out = []
    prev = lo
    prev_road = False
    for st in streets:
        out.append((prev, st.coord_m - st.half_width_m, prev_road, True))
        prev = st.coord_m + st.half_width_m
        prev_road = True
    out.append((prev, hi, prev_road, False))
    return out


class _Side(NamedTuple):
    """A block side facing a road: its start, unit vector along it, inward normal and length."""

    origin: NDArrayF64
    along: NDArrayF64
    inward: NDArrayF64
    length: float

    @property
    def yaw(self) -> float:
        """Heading along the side."""
        return math.atan2(self.along[1], self.along[0])


def populate_blocks(
    fill_rect: FillRect,
    city_streets: tuple[tuple[Street, ...], tuple[Street, ...]],
    bounds: tuple[float, float, float, float],
    rng: np.random.Generator,
    boxes: BoxBuilder,
    statics: list[StaticObject],
) -> None:
    """Furnish every block side that faces a road, side by side (the order draws `rng`)."""
    x_streets, y_streets = city_streets
    x_iv = _intervals(x_streets, bounds[0], bounds[2])
    y_iv = _intervals(y_streets, bounds[1], bounds[3])
    obj = IdGen(1_000_000)
    for bx, (x0, x1, road_w, road_e) in enumerate(x_iv):
        for by, (y0, y1, road_s, road_n) in enumerate(y_iv):
            depth_limit = min(x1 - x0, y1 - y0) / 2 - SIDEWALK_WIDTH_M - 1.5
            for side in _road_sides((x0, x1, y0, y1), (road_s, road_n, road_w, road_e)):
                _paint_sidewalk(fill_rect, side)
                _add_curb(boxes, side, rng, obj)
                if depth_limit >= 4.0:
                    _add_buildings(boxes, side, depth_limit, rng, obj)
                _add_trees(boxes, side, rng, obj)
                _add_poles(boxes, statics, side, rng, obj, f"{bx}-{by}")
                _add_corner(boxes, statics, side, rng, obj, f"{bx}-{by}")


def _road_sides(
    block: tuple[float, float, float, float], roads: tuple[bool, bool, bool, bool]
) -> list[_Side]:
    """The sides of block (x0, x1, y0, y1) with a road to the (south, north, west, east), in that order."""
    x0, x1, y0, y1 = block
    road_s, road_n, road_w, road_e = roads
    sides = []
    if road_s:
        sides.append(_Side(np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0))
    if road_n:
        sides.append(_Side(np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0))
    if road_w:
        sides.append(_Side(np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), y1 - y0))
    if road_e:
        sides.append(_Side(np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0))
    return sides


def _paint_sidewalk(fill_rect: FillRect, side: _Side) -> None:
    """The sidewalk band along a side, wrapped around the corners of the side."""
    origin, along, inward, length = side
    a = origin + inward * SIDEWALK_WIDTH_M
    b = origin + along * length
    fill_rect(
        float(min(origin[0], a[0], b[0])),
        float(max(origin[0], a[0], b[0])),
        float(min(origin[1], a[1], b[1])),
        float(max(origin[1], a[1], b[1])),
        scene.GM_SIDEWALK,
    )
    corner_b = b + inward * SIDEWALK_WIDTH_M
    fill_rect(
        float(min(a[0], corner_b[0], origin[0])),
        float(max(a[0], corner_b[0], origin[0])),
        float(min(a[1], corner_b[1], origin[1])),
        float(max(a[1], corner_b[1], origin[1])),
        scene.GM_SIDEWALK,
    )


def _add_curb(boxes: BoxBuilder, side: _Side, rng: np.random.Generator, obj: IdGen) -> None:
    """The curb of a side, in short pieces so that each has a tight bounding sphere for culling."""
    origin, along, inward, length = side
    pieces = max(1, math.ceil(length / CURB_PIECE_M))
    curb_id = obj()
    for q in range(pieces):
        mid = origin + along * (length * (q + 0.5) / pieces) + inward * CURB_WIDTH_M / 2
        boxes.add(
            (float(mid[0]), float(mid[1]), CURB_HEIGHT_M / 2),
            (length / pieces, CURB_WIDTH_M, CURB_HEIGHT_M),
            side.yaw,
            scene.MAT_CONCRETE,
            scene.CLASS_ID["curb"],
            (0.72, 0.71, 0.68),
            int(rng.integers(1 << 30)),
            curb_id,
        )


def _add_buildings(
    boxes: BoxBuilder, side: _Side, depth_limit: float, rng: np.random.Generator, obj: IdGen
) -> None:
    """Buildings along a side, with random gaps, no deeper than `depth_limit`."""
    origin, along, inward, length = side
    t = SIDEWALK_WIDTH_M + 1.0
    while t < length - SIDEWALK_WIDTH_M - 5.0:
        if rng.random() < 0.15:
            t += float(rng.uniform(4.0, 10.0))
            continue
        w = float(min(rng.uniform(8.0, 22.0), length - SIDEWALK_WIDTH_M - 1.0 - t))
        if w < 4.0:
            break
        d = float(rng.uniform(6.0, min(16.0, depth_limit))) if depth_limit > 6.0 else depth_limit
        h = float(rng.uniform(5.0, 28.0))
        c = origin + along * (t + w / 2) + inward * (SIDEWALK_WIDTH_M + 0.5 + d / 2)
        col = _FACADE_COLORS[int(rng.integers(len(_FACADE_COLORS)))]
        tint = rng.uniform(0.9, 1.1, 3)
        cv = np.clip(np.array(col) * tint, 0, 1)
        color = (float(cv[0]), float(cv[1]), float(cv[2]))
        boxes.add(
            (float(c[0]), float(c[1]), h / 2),
            (w, d, h),
            side.yaw,
            scene.MAT_FACADE,
            scene.CLASS_ID["building"],
            color,
            int(rng.integers(1 << 30)),
            obj(),
        )
        t += w + float(rng.uniform(0.0, 1.5))


def _add_trees(boxes: BoxBuilder, side: _Side, rng: np.random.Generator, obj: IdGen) -> None:
    """Trees along the curb of a side, at random spacing, some places left empty."""
    origin, along, inward, length = side
    yaw = side.yaw
    t = SIDEWALK_WIDTH_M + 4.0 + float(rng.uniform(0, 6))
    while t < length - SIDEWALK_WIDTH_M - 4.0:
        pos = origin + along * t + inward * 1.0
        if rng.random() < 0.75:
            oid = obj()
            seed = int(rng.integers(1 << 30))
            trunk_h = float(rng.uniform(2.0, 3.0))
            canopy = float(rng.uniform(2.0, 3.6))
            boxes.add(
                (float(pos[0]), float(pos[1]), trunk_h / 2),
                (0.3, 0.3, trunk_h),
                yaw,
                scene.MAT_BARK,
                scene.CLASS_ID["vegetation"],
                (0.36, 0.27, 0.18),
                seed,
                oid,
            )
            g = float(rng.uniform(0.8, 1.15))
            boxes.add(
                (float(pos[0]), float(pos[1]), trunk_h + canopy / 2 - 0.3),
                (canopy, canopy * float(rng.uniform(0.8, 1.0)), canopy),
                yaw + float(rng.uniform(0, 1.5)),
                scene.MAT_FOLIAGE,
                scene.CLASS_ID["vegetation"],
                (0.22 * g, 0.42 * g, 0.16 * g),
                seed + 1,
                oid,
            )
        t += float(rng.uniform(11.0, 17.0))


def _add_poles(
    boxes: BoxBuilder,
    statics: list[StaticObject],
    side: _Side,
    rng: np.random.Generator,
    obj: IdGen,
    block: str,
) -> None:
    """Poles along the curb of a side, now and then a sign near one."""
    origin, along, inward, length = side
    t = SIDEWALK_WIDTH_M + 8.0
    while t < length - SIDEWALK_WIDTH_M - 6.0:
        pos = origin + along * t + inward * 0.5
        boxes.add(
            (float(pos[0]), float(pos[1]), 3.75),
            (0.2, 0.2, 7.5),
            side.yaw,
            scene.MAT_METAL,
            scene.CLASS_ID["pole"],
            (0.45, 0.46, 0.48),
            int(rng.integers(1 << 30)),
            obj(),
        )
        t += float(rng.uniform(25.0, 35.0))
        # Occasionally a sign on the pole's neighbour.
        if rng.random() < 0.4 and t < length - SIDEWALK_WIDTH_M - 6.0:
            sp = origin + along * (t - 12.0) + inward * 0.6
            _add_sign(boxes, statics, sp, side.yaw, "SIGN", rng, obj(), f"sign-{block}-{len(statics)}")


def _add_corner(
    boxes: BoxBuilder,
    statics: list[StaticObject],
    side: _Side,
    rng: np.random.Generator,
    obj: IdGen,
    block: str,
) -> None:
    """A stop sign at the end of a side and bollards at its start, each only sometimes."""
    origin, along, inward, length = side
    corner = origin + along * (length - SIDEWALK_WIDTH_M + 0.5) + inward * 0.6
    if rng.random() < 0.6:
        _add_sign(boxes, statics, corner, side.yaw, "STOP_SIGN", rng, obj(), f"stop-{block}-{len(statics)}")
    if rng.random() < 0.6:
        for q in range(3):
            bp = origin + along * (SIDEWALK_WIDTH_M + 0.6 + 1.2 * q) + inward * 0.45
            oid = obj()
            boxes.add(
                (float(bp[0]), float(bp[1]), 0.45),
                (0.2, 0.2, 0.9),
                0.0,
                scene.MAT_BOLLARD,
                scene.CLASS_ID["bollard"],
                (0.85, 0.72, 0.15),
                int(rng.integers(1 << 30)),
                oid,
            )
            statics.append(
                StaticObject(
                    f"bollard-{block}-{len(statics)}",
                    "BOLLARD",
                    (float(bp[0]), float(bp[1]), 0.45),
                    (0.2, 0.2, 0.9),
                    0.0,
                )
            )


def _add_sign(
    boxes: BoxBuilder,
    statics: list[StaticObject],
    pos: NDArrayF64,
    yaw: float,
    category: str,
    rng: np.random.Generator,
    oid: int,
    key: str,
) -> None:
    boxes.add(
        (float(pos[0]), float(pos[1]), 1.1),
        (0.08, 0.08, 2.2),
        yaw,
        scene.MAT_METAL,
        scene.CLASS_ID["pole"],
        (0.5, 0.5, 0.52),
        int(rng.integers(1 << 30)),
        oid,
    )
    size = 0.75 if category == "STOP_SIGN" else float(rng.uniform(0.5, 0.9))
    color = (
        (0.75, 0.08, 0.08)
        if category == "STOP_SIGN"
        else ((0.1, 0.3, 0.7), (0.1, 0.5, 0.2), (0.9, 0.8, 0.1))[int(rng.integers(3))]
    )
    # The plate faces along the street (towards traffic): its thin axis is the box's x.
    cz = 2.2 + size / 2
    boxes.add(
        (float(pos[0]), float(pos[1]), cz),
        (0.05, size, size),
        yaw,
        scene.MAT_SIGN,
        scene.CLASS_ID["traffic_sign"],
        color,
        int(rng.integers(1 << 30)),
        oid,
    )
    statics.append(StaticObject(key, category, (float(pos[0]), float(pos[1]), cz), (0.05, size, size), yaw))
