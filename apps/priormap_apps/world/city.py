"""Procedural city layout: a grid street network, its AV2 vector map, ground raster and static objects.

Streets run along x (at fixed y) and along y (at fixed x), each with 1 or 2 lanes per direction
(right-hand traffic), a parking strip at each curb, sidewalks and building lots. All lengths in metres,
the city frame has z up and the ground at z = 0.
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
from priormap_apps.world.scene import BoxBuilder, BoxSet

LANE_WIDTH_M = 3.5
PARKING_WIDTH_M = 2.5
SIDEWALK_WIDTH_M = 3.5
CROSSWALK_LENGTH_M = 3.0
CURB_WIDTH_M = 0.25
CURB_HEIGHT_M = 0.15
CURB_PIECE_M = 4.0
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


def _point(xy: NDArrayF64) -> dict[str, float]:
    return {"x": round(float(xy[0]), 3), "y": round(float(xy[1]), 3), "z": 0.0}


def _polyline(xy: NDArrayF64) -> list[dict[str, float]]:
    return [_point(p) for p in xy]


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


def _crossings(st: Street, others: tuple[Street, ...]) -> list[tuple[float, float]]:
    """(along coordinate, half width) of the streets crossing `st`, in order."""
    return [(o.coord_m, o.half_width_m) for o in others]


def _centre_mark(st: Street) -> str:
    return "DOUBLE_SOLID_YELLOW" if st.lanes_per_dir >= 2 else "DASHED_YELLOW"


def _paint_street(p: _Painter, st: Street, crossings: list[tuple[float, float]]) -> None:
    hw = st.half_width_m
    p.street_rect(st, st.start_m - hw, st.end_m + hw, -hw, hw, scene.GM_ASPHALT)
    for (a_prev, w_prev), (a_next, w_next) in itertools.pairwise(crossings):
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


class _IdGen:
    def __init__(self, start: int) -> None:
        self.next = start

    def __call__(self) -> int:
        self.next += 1
        return self.next


def _bezier(p0: NDArrayF64, p1: NDArrayF64, p2: NDArrayF64, n: int = 9) -> NDArrayF64:
    t = np.linspace(0.0, 1.0, n)[:, None]
    out: NDArrayF64 = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
    return out


def _offset_polyline(centre: NDArrayF64, offset_left_m: float) -> NDArrayF64:
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    out: NDArrayF64 = centre + offset_left_m * left
    return out


def _build_vector_map(x_streets: tuple[Street, ...], y_streets: tuple[Street, ...]) -> dict[str, Any]:
    """AV2 vector map: lane segments (with connectors), crossings and drivable areas."""
    lane_id = _IdGen(10_000_000)
    crossing_id = _IdGen(20_000_000)
    area_id = _IdGen(30_000_000)
    lanes: dict[int, dict[str, Any]] = {}
    crossings: dict[int, dict[str, Any]] = {}
    areas: dict[int, dict[str, Any]] = {}
    # (street axis, street index, node index along, direction, lane j) -> lane id of the segment that
    # *ends* at that node ("in") or *starts* at it ("out").
    incoming: dict[tuple[int, int, int, int, int], int] = {}
    outgoing: dict[tuple[int, int, int, int, int], int] = {}
    entry_pts: dict[int, tuple[NDArrayF64, NDArrayF64]] = {}  # lane id -> (end point, unit dir)
    exit_pts: dict[int, tuple[NDArrayF64, NDArrayF64]] = {}  # lane id -> (start point, unit dir)

    for axis, streets, others in ((0, y_streets, x_streets), (1, x_streets, y_streets)):
        for si, st in enumerate(streets):
            hw = st.half_width_m
            cr = _crossings(st, others)
            for k in range(len(cr) - 1):
                s0, s1 = cr[k][0] + cr[k][1], cr[k + 1][0] - cr[k + 1][1]
                corners = st.to_xy(np.array([s0, s1, s1, s0]), np.array([-hw, -hw, hw, hw]))
                areas[area_id()] = {"area_boundary": _polyline(corners), "id": area_id.next}
                for cs in (s0, s1 - CROSSWALK_LENGTH_M):
                    e1 = st.to_xy(np.array([cs, cs]), np.array([-hw, hw]))
                    e2 = st.to_xy(np.array([cs + CROSSWALK_LENGTH_M] * 2), np.array([-hw, hw]))
                    crossings[crossing_id()] = {
                        "edge1": _polyline(e1),
                        "edge2": _polyline(e2),
                        "id": crossing_id.next,
                    }
                n = st.lanes_per_dir
                for direction in (1, -1):
                    rs = st.right_sign(direction)
                    along = np.array([s0, s1]) if direction == 1 else np.array([s1, s0])
                    ids = [lane_id() for _ in range(n)]
                    for j in range(n):
                        left = st.to_xy(along, rs * j * LANE_WIDTH_M)
                        right = st.to_xy(along, rs * (j + 1) * LANE_WIDTH_M)
                        lid = ids[j]
                        lanes[lid] = {
                            "id": lid,
                            "is_intersection": False,
                            "lane_type": "VEHICLE",
                            "left_lane_boundary": _polyline(left),
                            "left_lane_mark_type": _centre_mark(st) if j == 0 else "DASHED_WHITE",
                            "right_lane_boundary": _polyline(right),
                            "right_lane_mark_type": "SOLID_WHITE" if j == n - 1 else "DASHED_WHITE",
                            "successors": [],
                            "predecessors": [],
                            "right_neighbor_id": ids[j + 1] if j + 1 < n else None,
                            "left_neighbor_id": ids[j - 1] if j > 0 else None,
                        }
                        centre = st.to_xy(along, rs * (j + 0.5) * LANE_WIDTH_M)
                        u = st.unit(direction)
                        start_node, end_node = (k, k + 1) if direction == 1 else (k + 1, k)
                        outgoing[(axis, si, start_node, direction, j)] = lid
                        incoming[(axis, si, end_node, direction, j)] = lid
                        exit_pts[lid] = (centre[0], u)
                        entry_pts[lid] = (centre[1], u)

    # Intersection squares and connectors.
    for i, xs in enumerate(x_streets):
        for j, ys in enumerate(y_streets):
            cx, cy = xs.coord_m, ys.coord_m
            wx, wy = xs.half_width_m, ys.half_width_m
            sq = np.array([[cx - wx, cy - wy], [cx + wx, cy - wy], [cx + wx, cy + wy], [cx - wx, cy + wy]])
            areas[area_id()] = {"area_boundary": _polyline(sq), "id": area_id.next}
            # Approaches: (axis, street index, node index along that street, street).
            approaches = ((0, j, i, ys), (1, i, j, xs))
            for a_in, s_in, node_in, st_in in approaches:
                for d_in in (1, -1):
                    for a_out, s_out, node_out, st_out in approaches:
                        for d_out in (1, -1):
                            if a_in == a_out and d_in != d_out:
                                continue  # no U-turns
                            if a_in == a_out:
                                pairs = [(q, q) for q in range(st_in.lanes_per_dir)]
                            else:
                                u_in, u_out = st_in.unit(d_in), st_out.unit(d_out)
                                cross = u_in[0] * u_out[1] - u_in[1] * u_out[0]
                                if cross < 0:  # right turn: outermost lanes
                                    pairs = [(st_in.lanes_per_dir - 1, st_out.lanes_per_dir - 1)]
                                else:  # left turn: innermost lanes
                                    pairs = [(0, 0)]
                            for q_in, q_out in pairs:
                                src = incoming.get((a_in, s_in, node_in, d_in, q_in))
                                dst = outgoing.get((a_out, s_out, node_out, d_out, q_out))
                                if src is None or dst is None:
                                    continue
                                p0, u0 = entry_pts[src]
                                p2, u2 = exit_pts[dst]
                                if a_in == a_out:
                                    centre = np.stack([p0, p2])
                                else:
                                    # Control point: where the two lane centre lines cross.
                                    mat = np.stack([u0, -u2], axis=1)
                                    ab = np.linalg.solve(mat, p2 - p0)
                                    centre = _bezier(p0, p0 + ab[0] * u0, p2)
                                cid = lane_id()
                                lanes[cid] = {
                                    "id": cid,
                                    "is_intersection": True,
                                    "lane_type": "VEHICLE",
                                    "left_lane_boundary": _polyline(
                                        _offset_polyline(centre, LANE_WIDTH_M / 2)
                                    ),
                                    "left_lane_mark_type": "NONE",
                                    "right_lane_boundary": _polyline(
                                        _offset_polyline(centre, -LANE_WIDTH_M / 2)
                                    ),
                                    "right_lane_mark_type": "NONE",
                                    "successors": [dst],
                                    "predecessors": [src],
                                    "right_neighbor_id": None,
                                    "left_neighbor_id": None,
                                }
                                lanes[src]["successors"].append(cid)
                                lanes[dst]["predecessors"].append(cid)
    return {
        "pedestrian_crossings": {str(k): v for k, v in crossings.items()},
        "lane_segments": {str(k): v for k, v in lanes.items()},
        "drivable_areas": {str(k): v for k, v in areas.items()},
    }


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


def _populate_blocks(
    p: _Painter,
    city_streets: tuple[tuple[Street, ...], tuple[Street, ...]],
    bounds: tuple[float, float, float, float],
    rng: np.random.Generator,
    boxes: BoxBuilder,
    statics: list[StaticObject],
) -> None:
    x_streets, y_streets = city_streets
    x_iv = _intervals(x_streets, bounds[0], bounds[2])
    y_iv = _intervals(y_streets, bounds[1], bounds[3])
    obj = _IdGen(1_000_000)
    sem = scene.CLASS_ID
    for bx, (x0, x1, road_w, road_e) in enumerate(x_iv):
        for by, (y0, y1, road_s, road_n) in enumerate(y_iv):
            # Sides facing a road: (start point, unit along, inward normal, length).
            sides = []
            if road_s:
                sides.append((np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0))
            if road_n:
                sides.append((np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0))
            if road_w:
                sides.append((np.array([x0, y1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), y1 - y0))
            if road_e:
                sides.append((np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0))
            depth_limit = min(x1 - x0, y1 - y0) / 2 - SIDEWALK_WIDTH_M - 1.5
            for origin, along, inward, length in sides:
                yaw = math.atan2(along[1], along[0])
                a = origin + inward * SIDEWALK_WIDTH_M
                b = origin + along * length
                p.rect(
                    float(min(origin[0], a[0], b[0])),
                    float(max(origin[0], a[0], b[0])),
                    float(min(origin[1], a[1], b[1])),
                    float(max(origin[1], a[1], b[1])),
                    scene.GM_SIDEWALK,
                )
                # The sidewalk band also wraps around the corners of the side.
                corner_b = b + inward * SIDEWALK_WIDTH_M
                p.rect(
                    float(min(a[0], corner_b[0], origin[0])),
                    float(max(a[0], corner_b[0], origin[0])),
                    float(min(a[1], corner_b[1], origin[1])),
                    float(max(a[1], corner_b[1], origin[1])),
                    scene.GM_SIDEWALK,
                )
                # Curbs in short pieces, so that each piece has a tight bounding sphere for culling.
                pieces = max(1, math.ceil(length / CURB_PIECE_M))
                curb_id = obj()
                for q in range(pieces):
                    mid = origin + along * (length * (q + 0.5) / pieces) + inward * CURB_WIDTH_M / 2
                    boxes.add(
                        (float(mid[0]), float(mid[1]), CURB_HEIGHT_M / 2),
                        (length / pieces, CURB_WIDTH_M, CURB_HEIGHT_M),
                        yaw,
                        scene.MAT_CONCRETE,
                        sem["curb"],
                        (0.72, 0.71, 0.68),
                        int(rng.integers(1 << 30)),
                        curb_id,
                    )
                # Buildings.
                if depth_limit >= 4.0:
                    t = SIDEWALK_WIDTH_M + 1.0
                    while t < length - SIDEWALK_WIDTH_M - 5.0:
                        if rng.random() < 0.15:
                            t += float(rng.uniform(4.0, 10.0))
                            continue
                        w = float(min(rng.uniform(8.0, 22.0), length - SIDEWALK_WIDTH_M - 1.0 - t))
                        if w < 4.0:
                            break
                        d = (
                            float(rng.uniform(6.0, min(16.0, depth_limit)))
                            if depth_limit > 6.0
                            else depth_limit
                        )
                        h = float(rng.uniform(5.0, 28.0))
                        c = origin + along * (t + w / 2) + inward * (SIDEWALK_WIDTH_M + 0.5 + d / 2)
                        col = _FACADE_COLORS[int(rng.integers(len(_FACADE_COLORS)))]
                        tint = rng.uniform(0.9, 1.1, 3)
                        cv = np.clip(np.array(col) * tint, 0, 1)
                        color = (float(cv[0]), float(cv[1]), float(cv[2]))
                        boxes.add(
                            (float(c[0]), float(c[1]), h / 2),
                            (w, d, h),
                            yaw,
                            scene.MAT_FACADE,
                            sem["building"],
                            color,
                            int(rng.integers(1 << 30)),
                            obj(),
                        )
                        t += w + float(rng.uniform(0.0, 1.5))
                # Street furniture along the curb.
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
                            sem["vegetation"],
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
                            sem["vegetation"],
                            (0.22 * g, 0.42 * g, 0.16 * g),
                            seed + 1,
                            oid,
                        )
                    t += float(rng.uniform(11.0, 17.0))
                t = SIDEWALK_WIDTH_M + 8.0
                while t < length - SIDEWALK_WIDTH_M - 6.0:
                    pos = origin + along * t + inward * 0.5
                    boxes.add(
                        (float(pos[0]), float(pos[1]), 3.75),
                        (0.2, 0.2, 7.5),
                        yaw,
                        scene.MAT_METAL,
                        sem["pole"],
                        (0.45, 0.46, 0.48),
                        int(rng.integers(1 << 30)),
                        obj(),
                    )
                    t += float(rng.uniform(25.0, 35.0))
                    # Occasionally a sign on the pole's neighbour.
                    if rng.random() < 0.4 and t < length - SIDEWALK_WIDTH_M - 6.0:
                        sp = origin + along * (t - 12.0) + inward * 0.6
                        _add_sign(
                            boxes, statics, sp, yaw, "SIGN", rng, obj(), f"sign-{bx}-{by}-{len(statics)}"
                        )
                # Corners: stop sign and bollards near the crossing.
                corner = origin + along * (length - SIDEWALK_WIDTH_M + 0.5) + inward * 0.6
                if rng.random() < 0.6:
                    _add_sign(
                        boxes, statics, corner, yaw, "STOP_SIGN", rng, obj(), f"stop-{bx}-{by}-{len(statics)}"
                    )
                if rng.random() < 0.6:
                    for q in range(3):
                        bp = origin + along * (SIDEWALK_WIDTH_M + 0.6 + 1.2 * q) + inward * 0.45
                        oid = obj()
                        boxes.add(
                            (float(bp[0]), float(bp[1]), 0.45),
                            (0.2, 0.2, 0.9),
                            0.0,
                            scene.MAT_BOLLARD,
                            sem["bollard"],
                            (0.85, 0.72, 0.15),
                            int(rng.integers(1 << 30)),
                            oid,
                        )
                        statics.append(
                            StaticObject(
                                f"bollard-{bx}-{by}-{len(statics)}",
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
    sem = scene.CLASS_ID
    boxes.add(
        (float(pos[0]), float(pos[1]), 1.1),
        (0.08, 0.08, 2.2),
        yaw,
        scene.MAT_METAL,
        sem["pole"],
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
        sem["traffic_sign"],
        color,
        int(rng.integers(1 << 30)),
        oid,
    )
    statics.append(StaticObject(key, category, (float(pos[0]), float(pos[1]), cz), (0.05, size, size), yaw))


def _parking_slots(x_streets: tuple[Street, ...], y_streets: tuple[Street, ...]) -> NDArrayF64:
    slots = []
    for streets, others in ((y_streets, x_streets), (x_streets, y_streets)):
        for st in streets:
            cr = _crossings(st, others)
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
    _populate_blocks(painter, (x_streets, y_streets), bounds, rng, boxes, statics)
    for st in y_streets:
        _paint_street(painter, st, _crossings(st, x_streets))
    for st in x_streets:
        _paint_street(painter, st, _crossings(st, y_streets))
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
        vector_map=_build_vector_map(x_streets, y_streets),
        parking_slots=_parking_slots(x_streets, y_streets),
    )
