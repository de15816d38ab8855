"""Scheduled changes of the synthetic city between drives, with their ground truth.

`build_city` makes one static city. With `WorldConfig.changes` a few places of it change between logs, so
that a prior map built from earlier drives goes stale where later drives see something else, and the map's
change detector can be scored against known changes. Four kinds, each placed (deterministically from the
world seed) where the most logs drive, timed so that some of those logs see the old and some the new state:

- `barrier`: a row of construction cones, with a barrel at each end, closing one lane over 10-20 m, from a
  date on. No ego of a log after the date drives that lane there, and no agent of such a log crosses it.
- `divider_removed`: 15-30 m of a street's centre line repainted as plain asphalt, from a date on. The vector
  map of the logs after the date splits that street segment's lanes at the stretch's ends and marks the
  middle pieces' centre line NONE, so map ground truth (`priormap.data.mapgt`) lacks the stretch.
- `building`: a fence on a free lot behind a sidewalk (a small building where the lot is too short for one),
  from a date on.
- `parked_row`: 3-6 vehicles in a row of kerbside parking slots, present only in some logs (static in the
  prior's sense, but transient). No log parks any other vehicle in those slots.

This module places the changes. A log sees the city as it is at its first frame (`change_views.py`): the
boxes of its present changes are added to the city's boxes and their annotated cuboids to its static
objects, the ground is repainted through a lookup override (the raster is never copied) and the vector
map is edited.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from priormap.typing import NDArrayF64, NDArrayU8
from priormap_apps.world import scene
from priormap_apps.world.agents import Agent, agent_boxes, random_size
from priormap_apps.world.blocks import StaticObject
from priormap_apps.world.city import City, GroundRaster
from priormap_apps.world.scene import BoxBuilder, BoxSet
from priormap_apps.world.streets import (
    CROSSWALK_LENGTH_M,
    LANE_WIDTH_M,
    PARKING_WIDTH_M,
    SIDEWALK_WIDTH_M,
    Street,
)

if TYPE_CHECKING:
    from priormap_apps.world.generate import LogPlan, WorldConfig

KINDS = ("barrier", "divider_removed", "building", "parked_row")
NEAR_M = 30.0  # a log drives near a change when its ego passes within this distance of the region
TILE_M = 50.0  # side of the map tiles that `tile_keys` names
CLEARANCE_M = 1.5  # closest an ego passes a keep-clear area in a log that has the change
PERSISTENCE_LOGS = 2  # near logs wanted on each side of a dated change: a detector can then be asked to
# confirm what one drive saw with the next (and a removal with the one after), not only to flag it
CONE_SPACING_M = 1.5
CONE_SIZE_M = (0.4, 0.4, 0.7)
BARREL_SIZE_M = (0.6, 0.6, 0.95)
FENCE_SIZE_M = (0.2, 2.0)  # thickness, height
LOT_DEPTH_M = 6.0  # how deep behind the sidewalk a lot must be free
SLOT_PITCH_M = 6.5  # spacing of the city's parking slots
_SEPARATION_M = 2.0  # changes keep at least this far apart
_OBJECT_ID_BASE = 7_000_000  # object ids of change boxes (the city's start at 1e6, agents' at 5e6)
_HOUR_NS = 3600 * 10**9
_ORANGE = (0.95, 0.42, 0.08)


@dataclass(frozen=True)
class DividerCut:
    """A stretch of a street's centre line, as the vector map loses it.

    Attributes:
        axis: the street's axis (0: runs along x at y = `coord_m`, 1: along y at x = `coord_m`).
        coord_m: the centre line's position across that axis.
        along_m: (start, end) of the stretch along the axis.
        half_width_m: the street's half width (its lanes lie within it of the centre line).
    """

    axis: int
    coord_m: float
    along_m: tuple[float, float]
    half_width_m: float


@dataclass(frozen=True, eq=False)
class WorldChange:
    """One scheduled change of the city.

    Attributes:
        change_id: unique within the world, e.g. `barrier-0`.
        kind: one of `KINDS`.
        region_xy_m: (4, 2) corners of the changed area in the city frame, counter-clockwise.
        from_time_ns: the change exists in the logs that start at or after this time (None: `parked_row`).
        present_in_logs: for `parked_row`, the indices of the logs where it is present (None otherwise).
        boxes: the boxes the change adds (empty for `divider_removed`).
        annotated: the cuboids of the annotated ones among them, keyed like the city's static objects.
        repaint: (r0, r1, c0, c1, material): ground-raster cells [r0, r1) x [c0, c1) and their new material.
        divider: the centre-line stretch the vector map loses (`divider_removed`).
        keep_clear_xy_m: (4, 2) area no ego or agent enters in a log that has the change (None: off-road).
        clear_in_all_logs: agents keep out of `keep_clear_xy_m` in every log, not only where present.
    """

    change_id: str
    kind: str
    region_xy_m: NDArrayF64
    from_time_ns: int | None
    present_in_logs: tuple[int, ...] | None
    boxes: BoxSet
    annotated: tuple[StaticObject, ...] = ()
    repaint: tuple[int, int, int, int, int] | None = None
    divider: DividerCut | None = None
    keep_clear_xy_m: NDArrayF64 | None = None
    clear_in_all_logs: bool = False

    def present(self, index: int, start_ns: int) -> bool:
        """Whether the log with this index and first timestamp sees the changed state."""
        if self.present_in_logs is not None:
            return index in self.present_in_logs
        return self.from_time_ns is not None and start_ns >= self.from_time_ns


@dataclass(frozen=True, eq=False)
class RepaintedGround(GroundRaster):
    """A ground raster with rectangles of cells repainted at lookup time, sharing the city's raster.

    Attributes:
        patches: (r0, r1, c0, c1, material) per rectangle, applied in order.
    """

    patches: tuple[tuple[int, int, int, int, int], ...] = ()

    def lookup(self, x_m: NDArrayF64, y_m: NDArrayF64) -> NDArrayU8:
        """Material at city points, the patches over the raster's."""
        out = super().lookup(x_m, y_m)
        c = np.floor((x_m - self.x0_m) / self.res_m)
        r = np.floor((y_m - self.y0_m) / self.res_m)
        for r0, r1, c0, c1, material in self.patches:
            out[(r >= r0) & (r < r1) & (c >= c0) & (c < c1)] = material
        return out


# --- geometry ---------------------------------------------------------------------------------------


def _aabb(p: NDArrayF64, q: NDArrayF64) -> NDArrayF64:
    """Counter-clockwise corners of the axis-aligned rectangle with opposite corners p and q."""
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]], dtype=np.float64)


def _street_rect(st: Street, a0: float, a1: float, c0: float, c1: float) -> NDArrayF64:
    """The rectangle along [a0, a1] x across [c0, c1] of a street."""
    return _aabb(st.to_xy(a0, c0), st.to_xy(a1, c1))


def rect_distance(points: NDArrayF64, rect: NDArrayF64) -> NDArrayF64:
    """(N,) distance of (N, 2) points to a rectangle given by its (4, 2) corners in order (0 inside)."""
    e1, e2 = rect[1] - rect[0], rect[3] - rect[0]
    l1, l2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    rel = points - rect[0]
    u = (rel[:, 0] * e1[0] + rel[:, 1] * e1[1]) / l1
    v = (rel[:, 0] * e2[0] + rel[:, 1] * e2[1]) / l2
    du = np.maximum(0.0, np.maximum(-u, u - l1))
    dv = np.maximum(0.0, np.maximum(-v, v - l2))
    out: NDArrayF64 = np.hypot(du, dv)
    return out


def _separation(a: NDArrayF64, b: NDArrayF64) -> float:
    """Gap between the axis-aligned bounds of two regions (0 where they touch or overlap)."""
    gap = np.maximum(0.0, np.maximum(a.min(0) - b.max(0), b.min(0) - a.max(0)))
    return float(np.hypot(*gap))


def tile_keys(region: NDArrayF64, tile_m: float = TILE_M) -> list[tuple[int, int]]:
    """The tiles (floor(x / tile_m), floor(y / tile_m)) whose square overlaps a convex region with area."""
    lo = np.floor(region.min(0) / tile_m).astype(np.int64)
    hi = np.maximum(lo, np.ceil(region.max(0) / tile_m).astype(np.int64) - 1)
    edges = np.diff(np.vstack([region, region[:1]]), axis=0)
    axes = [np.array([1.0, 0.0]), np.array([0.0, 1.0])] + [np.array([-e[1], e[0]]) for e in edges]
    pa = [region @ ax for ax in axes]
    keys = []
    for tx, ty in itertools.product(range(lo[0], hi[0] + 1), range(lo[1], hi[1] + 1)):
        square = _aabb(np.array([tx, ty]) * tile_m, np.array([tx + 1, ty + 1]) * tile_m)
        # Separating axes: overlapping projections with positive length on every axis.
        pb = [square @ ax for ax in axes]
        if all(max(a.min(), b.min()) < min(a.max(), b.max()) - 1e-9 for a, b in zip(pa, pb, strict=True)):
            keys.append((int(tx), int(ty)))
    return keys


def ego_path(xy_m: NDArrayF64, step_m: float = 0.5) -> NDArrayF64:
    """(F, 2) ego positions resampled every `step_m` along their polyline (frames can be far apart)."""
    if xy_m.shape[0] < 2:
        return xy_m
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy_m, axis=0).T))])
    t = np.append(np.arange(0.0, s[-1], step_m), s[-1])
    return np.stack([np.interp(t, s, xy_m[:, 0]), np.interp(t, s, xy_m[:, 1])], axis=1)


def _segments(city: City) -> Iterator[tuple[Street, float, float]]:
    """Every street's roadway between two crossings: (street, along start, along end)."""
    for streets, others in ((city.y_streets, city.x_streets), (city.x_streets, city.y_streets)):
        for st in streets:
            for a, b in itertools.pairwise(others):
                yield st, a.coord_m + a.half_width_m, b.coord_m - b.half_width_m


def _yaw(st: Street, direction: int) -> float:
    u = st.unit(direction)
    return math.atan2(float(u[1]), float(u[0]))


# --- candidate changes --------------------------------------------------------------------------------


def _barrier(
    st: Street, direction: int, lane: int, a0: float, count: int, rng: np.random.Generator, cid: str
) -> WorldChange:
    """Cones every `CONE_SPACING_M` on the centre of one lane from along a0, a barrel at each end."""
    rs = st.right_sign(direction)
    across = rs * (lane + 0.5) * LANE_WIDTH_M
    yaw = _yaw(st, direction)
    boxes, annotated = BoxBuilder(), []
    oid = _OBJECT_ID_BASE + 1000 * KINDS.index("barrier")
    sem, mat = scene.CLASS_ID["construction"], scene.MAT_BOLLARD
    for q in range(count):
        x, y = (float(v) for v in st.to_xy(a0 + q * CONE_SPACING_M, across))
        seed = int(rng.integers(1 << 30))
        if q in (0, count - 1):
            size, category = BARREL_SIZE_M, "CONSTRUCTION_BARREL"
            boxes.add((x, y, size[2] / 2), size, yaw, mat, sem, _ORANGE, seed, oid + q)
        else:
            size, category = CONE_SIZE_M, "CONSTRUCTION_CONE"
            base = (size[0], size[1], 0.05)
            body = (0.26, 0.26, size[2] - 0.05)
            boxes.add((x, y, 0.025), base, yaw, mat, sem, _ORANGE, seed, oid + q)
            boxes.add((x, y, 0.05 + body[2] / 2), body, yaw, mat, sem, _ORANGE, seed, oid + q)
        annotated.append(StaticObject(f"{cid}-{q}", category, (x, y, size[2] / 2), size, yaw))
    a1 = a0 + (count - 1) * CONE_SPACING_M
    return WorldChange(
        change_id=cid,
        kind="barrier",
        region_xy_m=_street_rect(
            st, a0 - 0.5, a1 + 0.5, rs * lane * LANE_WIDTH_M, rs * (lane + 1) * LANE_WIDTH_M
        ),
        from_time_ns=None,
        present_in_logs=None,
        boxes=boxes.build(),
        annotated=tuple(annotated),
        keep_clear_xy_m=_street_rect(st, a0 - 0.3, a1 + 0.3, across - 0.3, across + 0.3),
    )


def _barrier_sites(city: City, rng: np.random.Generator, cid: str) -> list[WorldChange]:
    """A closure of every lane of every street segment, at a random place along it."""
    out = []
    for st, s0, s1 in _segments(city):
        lo, hi = s0 + CROSSWALK_LENGTH_M + 1.0, s1 - CROSSWALK_LENGTH_M - 1.0
        count = int(rng.integers(8, 15))  # 10.5 .. 19.5 m of cones
        length = (count - 1) * CONE_SPACING_M
        if hi - lo < length:
            continue
        a0 = float(rng.uniform(lo, hi - length))
        for direction, lane in itertools.product((1, -1), range(st.lanes_per_dir)):
            out.append(_barrier(st, direction, lane, a0, count, rng, cid))
    return out


def _divider_sites(city: City, rng: np.random.Generator, cid: str) -> list[WorldChange]:
    """15-30 m (or what the segment's paint allows, >= 6 m) of every street segment's centre line."""
    g = city.ground
    out = []
    for st, s0, s1 in _segments(city):
        lo, hi = s0 + CROSSWALK_LENGTH_M + 1.5, s1 - CROSSWALK_LENGTH_M - 1.5  # inside the painted part
        length = min(float(rng.uniform(15.0, 30.0)), hi - lo)
        if length < 6.0:
            continue
        a0 = float(rng.uniform(lo, hi - length))
        # Snap to the raster's cells, rounded as the city's painter rounds them.
        p, q = st.to_xy(a0, -0.3), st.to_xy(a0 + length, 0.3)
        c0, c1 = sorted(round((v - g.x0_m) / g.res_m) for v in (p[0], q[0]))
        r0, r1 = sorted(round((v - g.y0_m) / g.res_m) for v in (p[1], q[1]))
        region = _aabb(
            np.array([g.x0_m + c0 * g.res_m, g.y0_m + r0 * g.res_m]),
            np.array([g.x0_m + c1 * g.res_m, g.y0_m + r1 * g.res_m]),
        )
        along = (float(region[0, st.axis]), float(region[2, st.axis]))
        out.append(
            WorldChange(
                change_id=cid,
                kind="divider_removed",
                region_xy_m=region,
                from_time_ns=None,
                present_in_logs=None,
                boxes=BoxSet.empty(),
                repaint=(r0, r1, c0, c1, scene.GM_ASPHALT),
                divider=DividerCut(st.axis, st.coord_m, along, st.half_width_m),
            )
        )
    return out


def _longest_gap(
    bounds: NDArrayF64, st: Street, a0: float, a1: float, c0: float, c1: float
) -> tuple[float, float]:
    """The longest along-interval of [a0, a1] where the band across [c0, c1] meets no box's bounds."""
    band = _street_rect(st, a0, a1, c0, c1)
    lo, hi = band[0], band[2]
    hit = np.all((bounds[:, :2] < hi) & (bounds[:, 2:] > lo), axis=1)
    taken = sorted(zip(bounds[hit, st.axis], bounds[hit, 2 + st.axis], strict=True))
    best, start = (a0, a0), a0
    for b0, b1 in [*taken, (a1, a1)]:
        if min(b0, a1) - start > best[1] - best[0]:
            best = (start, min(b0, a1))
        start = max(start, b1)
    return best


def _wall(st: Street, mid: float, size: tuple[float, float, float], across: float, cid: str) -> WorldChange:
    """One box along a street, centred at (`mid`, `across`): a fence if it is thin, else a small building."""
    length, depth, height = size
    oid = _OBJECT_ID_BASE + 1000 * KINDS.index("building")
    fence = depth < 1.0
    material = scene.MAT_CONCRETE if fence else scene.MAT_FACADE
    semantic = scene.CLASS_ID["fence" if fence else "building"]
    color = (0.55, 0.53, 0.5) if fence else (0.70, 0.64, 0.55)
    x, y = (float(v) for v in st.to_xy(mid, across))
    boxes = BoxBuilder()
    boxes.add((x, y, height / 2), size, _yaw(st, 1), material, semantic, color, oid, oid)
    return WorldChange(
        change_id=cid,
        kind="building",
        region_xy_m=_street_rect(
            st, mid - length / 2, mid + length / 2, across - depth / 2, across + depth / 2
        ),
        from_time_ns=None,
        present_in_logs=None,
        boxes=boxes.build(),
    )


def _box_bounds(b: BoxSet) -> NDArrayF64:
    """(B, 4) x_min, y_min, x_max, y_max of each box's footprint."""
    c, s = np.abs(np.cos(b.yaw_rad)), np.abs(np.sin(b.yaw_rad))
    ext = np.stack([c * b.half_m[:, 0] + s * b.half_m[:, 1], s * b.half_m[:, 0] + c * b.half_m[:, 1]], 1)
    return np.concatenate([b.center_m[:, :2] - ext, b.center_m[:, :2] + ext], axis=1)


def _building_sites(city: City, rng: np.random.Generator, cid: str) -> list[WorldChange]:
    """A new fence or small building on the longest free lot (>= 5 m) of each side of each street segment.

    A fence (10-20 m) where the lot allows one, else a small building filling the lot.
    """
    bounds = _box_bounds(city.boxes)
    out = []
    for st, s0, s1 in _segments(city):
        front = st.half_width_m + SIDEWALK_WIDTH_M + 0.5  # where the facades stand
        for side in (1.0, -1.0):
            c0, c1 = sorted((side * front, side * (front + LOT_DEPTH_M)))
            g0, g1 = _longest_gap(
                bounds, st, s0 + SIDEWALK_WIDTH_M + 1.0, s1 - SIDEWALK_WIDTH_M - 1.0, c0, c1
            )
            free = g1 - g0 - 1.0
            if free < 4.0:
                continue
            if free >= 10.0:
                size, across = (float(rng.uniform(10.0, min(20.0, free))), *FENCE_SIZE_M), front + 0.5
            else:
                size, across = (free, 5.0, float(rng.uniform(3.5, 6.0))), front + 2.5
            mid = float(rng.uniform(g0 + 0.5 + size[0] / 2, g1 - 0.5 - size[0] / 2))
            out.append(_wall(st, mid, size, side * across, cid))
    return out


def _hoarding_sites(city: City, rng: np.random.Generator, cid: str) -> list[WorldChange]:
    """A 10-20 m site hoarding along each side of each street segment, between sidewalk and facades.

    The fallback for `building` where no free lot is near where logs drive.
    """
    bounds = _box_bounds(city.boxes)
    out = []
    for st, s0, s1 in _segments(city):
        edge = st.half_width_m + SIDEWALK_WIDTH_M
        for side in (1.0, -1.0):
            c0, c1 = sorted((side * (edge + 0.05), side * (edge + 0.25)))
            g0, g1 = _longest_gap(
                bounds, st, s0 + SIDEWALK_WIDTH_M + 1.0, s1 - SIDEWALK_WIDTH_M - 1.0, c0, c1
            )
            length = min(float(rng.uniform(10.0, 20.0)), g1 - g0 - 1.0)
            if length < 10.0:
                continue
            mid = float(rng.uniform(g0 + 0.5 + length / 2, g1 - 0.5 - length / 2))
            out.append(_wall(st, mid, (length, FENCE_SIZE_M[0], 2.2), side * (edge + 0.15), cid))
    return out


def _slot_runs(slots: NDArrayF64) -> list[tuple[int, int]]:
    """[start, stop) index ranges of consecutive parking slots in one row (same heading, one pitch apart)."""
    runs, start = [], 0
    for k in range(1, slots.shape[0] + 1):
        if k == slots.shape[0] or not (
            abs(slots[k, 2] - slots[k - 1, 2]) < 1e-6
            and abs(float(np.hypot(*(slots[k, :2] - slots[k - 1, :2]))) - SLOT_PITCH_M) < 1e-3
        ):
            runs.append((start, k))
            start = k
    return runs


def _parked_row(city: City, first: int, count: int, rng: np.random.Generator, cid: str) -> WorldChange:
    """`count` parked vehicles in slots first, first + 1, ... of a row."""
    slots = city.parking_slots[first : first + count]
    row = []
    for q, (x, y, yaw) in enumerate(slots):
        color = rng.uniform(0.1, 0.9, 3)
        row.append(
            Agent(
                f"{cid}-{q}",
                "REGULAR_VEHICLE",
                random_size("REGULAR_VEHICLE", rng),
                (float(x), float(y)),
                float(yaw),
                0.0,
                (float(color[0]), float(color[1]), float(color[2])),
                int(rng.integers(1 << 30)),
            )
        )
    u = np.abs([math.cos(slots[0, 2]), math.sin(slots[0, 2])])
    half = u * SLOT_PITCH_M / 2 + u[::-1] * PARKING_WIDTH_M / 2
    region = _aabb(slots[:, :2].min(0) - half, slots[:, :2].max(0) + half)
    annotated = tuple(
        StaticObject(ag.key, ag.category, (*ag.start_xy_m, ag.size_m[2] / 2), ag.size_m, ag.heading_rad)
        for ag in row
    )
    return WorldChange(
        change_id=cid,
        kind="parked_row",
        region_xy_m=region,
        from_time_ns=None,
        present_in_logs=None,
        boxes=agent_boxes(row, 0.0, id_base=_OBJECT_ID_BASE + 1000 * KINDS.index("parked_row")),
        annotated=annotated,
        keep_clear_xy_m=region,
        clear_in_all_logs=True,
    )


def _parked_sites(city: City, rng: np.random.Generator, cid: str) -> list[WorldChange]:
    """3-6 vehicles at a random place of every row of at least 3 kerbside slots."""
    out = []
    for start, stop in _slot_runs(city.parking_slots):
        if stop - start < 3:
            continue
        count = min(int(rng.integers(3, 7)), stop - start)
        first = start + int(rng.integers(stop - start - count + 1))
        out.append(_parked_row(city, first, count, rng, cid))
    return out


# --- placement -------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Scored:
    """A candidate with the logs driving near it and those whose ego would run into it."""

    order: int
    change: WorldChange
    near: list[int]
    blocked: set[int]

    @property
    def splits(self) -> list[int]:
        """The k where a from-time between near logs k - 1 and k leaves every blocked log before it."""
        last = max(self.blocked, default=-1)
        return [k for k in range(1, len(self.near)) if self.near[k - 1] >= last]

    @property
    def balance(self) -> int:
        """The most near logs on the thinner side of any split (0: no split)."""
        return max((min(k, len(self.near) - k) for k in self.splits), default=0)

    @property
    def feasible(self) -> bool:
        """Whether some near logs can see each state without an ego running into the change."""
        if self.change.kind == "parked_row":
            return len(self.near) >= 2 and any(k not in self.blocked for k in self.near)
        return bool(self.splits)


def _score(k: int, change: WorldChange, paths: Sequence[NDArrayF64]) -> _Scored:
    near = [i for i, p in enumerate(paths) if p.size and rect_distance(p, change.region_xy_m).min() <= NEAR_M]
    clear = change.keep_clear_xy_m
    blocked = (
        set() if clear is None else {i for i in near if rect_distance(paths[i], clear).min() < CLEARANCE_M}
    )
    return _Scored(k, change, near, blocked)


def _timing(
    pick: _Scored, starts: Sequence[int], rng: np.random.Generator
) -> tuple[int | None, tuple[int, ...] | None]:
    """(from_time_ns, present_in_logs) of the chosen candidate."""
    if pick.change.kind == "parked_row":
        free = [i for i in range(len(starts)) if i not in pick.blocked]
        present = {i for i in free if rng.random() < 0.5}
        near_free = [i for i in pick.near if i not in pick.blocked]
        if near_free and not present.intersection(near_free):
            present.add(near_free[int(rng.integers(len(near_free)))])
        shown = sorted(present.intersection(pick.near))
        if len(pick.near) >= 2 and len(shown) == len(pick.near):
            present.discard(shown[int(rng.integers(len(shown)))])
        return None, tuple(sorted(present))
    if pick.splits:  # with PERSISTENCE_LOGS on each side where the near logs allow
        side = min(PERSISTENCE_LOGS, pick.balance)
        splits = [k for k in pick.splits if min(k, len(pick.near) - k) >= side]
        k = splits[int(rng.integers(len(splits)))]
        return (starts[pick.near[k - 1]] + starts[pick.near[k]]) // 2, None
    # No two near logs to split: after the last blocked log (before the first log if none is).
    last = max(pick.blocked, default=-1)
    if last < 0:
        return starts[0] - _HOUR_NS, None
    return (starts[last] + starts[last + 1]) // 2 if last + 1 < len(starts) else starts[-1] + _HOUR_NS, None


def _place(
    candidates: list[WorldChange],
    paths: Sequence[NDArrayF64],
    starts: Sequence[int],
    taken: list[NDArrayF64],
    rng: np.random.Generator,
    need_feasible: bool = False,
) -> WorldChange | None:
    """Choose a candidate clear of `taken` and time it.

    Feasible candidates come first (None if `need_feasible` and there is none), then those whose near logs
    can put `PERSISTENCE_LOGS` on each side of the date; the pick is by chance among up to three of those
    that the most logs drive near.
    """
    scored = [
        _score(k, ch, paths)
        for k, ch in enumerate(candidates)
        if all(_separation(ch.region_xy_m, t) >= _SEPARATION_M for t in taken)
    ]
    pool = [s for s in scored if s.feasible] or ([] if need_feasible else scored)
    if not pool:
        return None
    rank = {id(s): (min(PERSISTENCE_LOGS, s.balance), len(s.near)) for s in pool}
    best = max(rank.values())
    top = [s for s in pool if rank[id(s)] == best][:3]
    pick = top[int(rng.integers(len(top)))]
    from_time_ns, present = _timing(pick, starts, rng)
    return dataclasses.replace(pick.change, from_time_ns=from_time_ns, present_in_logs=present)


_SITES: tuple[tuple[str, Callable[[City, np.random.Generator, str], list[WorldChange]]], ...] = (
    ("barrier", _barrier_sites),
    ("divider_removed", _divider_sites),
    ("building", _building_sites),
    ("parked_row", _parked_sites),
)


def plan_changes(city: City, plans: Sequence[LogPlan], cfg: WorldConfig) -> tuple[WorldChange, ...]:
    """Place one change of each kind where the most logs drive, timed between those logs.

    The from-time of a dated change falls between the starts of two logs that drive near it (so earlier
    ones see the old state, later ones the new), after every log whose ego would run into it. A kind gets
    no change only when the city has no place for it (e.g. no free lot for `building`).

    Args:
        city: the static city.
        plans: every log of the world, in time order (not only the ones written).
        cfg: world config (its seed).

    Returns:
        The changes, in the order of `KINDS`.
    """
    rng = np.random.default_rng([cfg.seed, 3])
    paths = [ego_path(p.ego.xy_m) for p in plans]
    starts = [int(p.timestamps_ns[0]) for p in plans]
    out: list[WorldChange] = []
    for kind, sites in _SITES:
        cid, taken = f"{kind}-0", [c.region_xy_m for c in out]
        candidates = sites(city, rng, cid)
        change = _place(candidates, paths, starts, taken, rng, need_feasible=kind == "building")
        if change is None and kind == "building":  # no free lot where logs drive: a hoarding instead
            candidates += _hoarding_sites(city, rng, cid)
            change = _place(candidates, paths, starts, taken, rng)
        if change is not None:
            out.append(change)
    return tuple(out)


# --- the city as a log sees it ------------------------------------------------------------------------
