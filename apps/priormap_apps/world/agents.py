"""Traversals of the synthetic city: ego routes that revisit streets, and each log's dynamic objects."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from priormap.typing import NDArrayF64
from priormap_apps.world import scene
from priormap_apps.world.city import City
from priormap_apps.world.scene import BoxBuilder, BoxSet
from priormap_apps.world.streets import LANE_WIDTH_M, PARKING_WIDTH_M, SIDEWALK_WIDTH_M, Street

Node = tuple[int, int]


@dataclass(frozen=True, eq=False)
class EgoTrajectory:
    """Ego poses at the log's frames (planar: z = 0, no roll or pitch).

    Attributes:
        xy_m: (F, 2) positions of the egovehicle origin.
        yaw_rad: (F,) headings.
        nodes: the grid crossings the route passes, in order.
    """

    xy_m: NDArrayF64
    yaw_rad: NDArrayF64
    nodes: tuple[Node, ...]


@dataclass(frozen=True, eq=False)
class Agent:
    """A dynamic object moving on a straight line at constant speed (or parked).

    Attributes:
        key: stable name within the log (its track uuid derives from it).
        category: AV2 category.
        size_m: (length, width, height) of its cuboid.
        start_xy_m: position at the log's first frame.
        heading_rad: direction of motion and of the box's x axis.
        speed_mps: speed along the heading.
        color: body colour.
        seed: texture seed.
    """

    key: str
    category: str
    size_m: tuple[float, float, float]
    start_xy_m: tuple[float, float]
    heading_rad: float
    speed_mps: float
    color: tuple[float, float, float]
    seed: int

    def positions(self, times_s: NDArrayF64) -> NDArrayF64:
        """(F, 2) positions at `times_s` after the first frame."""
        u = np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
        out: NDArrayF64 = np.asarray(self.start_xy_m) + self.speed_mps * times_s[:, None] * u
        return out


def _neighbours(city: City, node: Node) -> list[Node]:
    i, j = node
    out = []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        a, b = i + di, j + dj
        if 0 <= a < len(city.x_streets) and 0 <= b < len(city.y_streets):
            out.append((a, b))
    return out


def _edge_street(city: City, a: Node, b: Node) -> Street:
    """The street that the edge a-b runs on."""
    return city.x_streets[a[0]] if a[0] == b[0] else city.y_streets[a[1]]


def plan_route(
    city: City,
    rng: np.random.Generator,
    start: tuple[Node, Node],
    length_m: float,
    known: frozenset[frozenset[Node]] = frozenset(),
) -> list[Node]:
    """A random walk over the street grid (no U-turns) that starts with the edge `start`.

    Args:
        city: the city.
        rng: random source.
        start: first edge (from, to).
        length_m: minimum length of the route.
        known: street segments (pairs of crossings) the walk keeps to wherever one continues it.

    Returns:
        The crossings passed, in order.
    """
    nodes = [start[0], start[1]]
    total = float(np.linalg.norm(city.node_xy(*start[1]) - city.node_xy(*start[0])))
    while total < length_m:
        prev, cur = nodes[-2], nodes[-1]
        options = [n for n in _neighbours(city, cur) if n != prev]
        options = [n for n in options if frozenset((cur, n)) in known] or options
        straight = (2 * cur[0] - prev[0], 2 * cur[1] - prev[1])
        if straight in options and rng.random() < 0.5:
            nxt = straight
        else:
            nxt = options[int(rng.integers(len(options)))]
        total += float(np.linalg.norm(city.node_xy(*nxt) - city.node_xy(*cur)))
        nodes.append(nxt)
    return nodes


def _lane_offset(st: Street, lane: int) -> float:
    return (lane + 0.5) * LANE_WIDTH_M


def route_polyline(city: City, nodes: list[Node], rng: np.random.Generator) -> NDArrayF64:
    """Dense (M, 2) centre line of a drive along `nodes`, keeping right, with lane changes and turns."""
    pts: list[NDArrayF64] = []
    lane_prev: int | None = None
    for k in range(len(nodes) - 1):
        a, b = nodes[k], nodes[k + 1]
        st = _edge_street(city, a, b)
        pa, pb = city.node_xy(*a), city.node_xy(*b)
        u = (pb - pa) / np.linalg.norm(pb - pa)
        right = np.array([u[1], -u[0]])
        # The lane for this edge depends on the next turn (left turns from the inner lane).
        if k + 2 < len(nodes):
            nxt = city.node_xy(*nodes[k + 2]) - pb
            cross = u[0] * nxt[1] - u[1] * nxt[0]
            lane = (
                0
                if cross > 1e-6
                else st.lanes_per_dir - 1
                if cross < -1e-6
                else int(rng.integers(st.lanes_per_dir))
            )
        else:
            lane = st.lanes_per_dir - 1
        lane_start = lane if lane_prev is None else min(lane_prev, st.lanes_per_dir - 1)
        # Half widths of the crossing streets at both ends of the edge.
        other_a = city.y_streets[a[1]] if a[0] == b[0] else city.x_streets[a[0]]
        other_b = city.y_streets[b[1]] if a[0] == b[0] else city.x_streets[b[0]]
        s0 = other_a.half_width_m + 2.0
        s1 = float(np.linalg.norm(pb - pa)) - other_b.half_width_m - 2.0
        off0, off1 = _lane_offset(st, lane_start), _lane_offset(st, lane)
        along = np.linspace(s0, s1, max(4, int((s1 - s0) / 2.0)))
        frac = np.clip((along - s0) / max(1.0, 0.6 * (s1 - s0)), 0.0, 1.0)
        frac = frac * frac * (3 - 2 * frac)
        off = off0 + (off1 - off0) * frac
        seg = pa + along[:, None] * u + off[:, None] * right
        if pts:
            # Join the previous edge's end to this edge's start with a quadratic Bezier through the corner.
            p0, p2 = pts[-1][-1], seg[0]
            u_prev = pts[-1][-1] - pts[-1][-2]
            u_prev /= np.linalg.norm(u_prev)
            mat = np.stack([u_prev, -u], axis=1)
            if abs(np.linalg.det(mat)) > 1e-6:
                ab = np.linalg.solve(mat, p2 - p0)
                ctrl = p0 + ab[0] * u_prev
            else:
                ctrl = (p0 + p2) / 2
            t = np.linspace(0.0, 1.0, 12)[1:-1, None]
            pts.append((1 - t) ** 2 * p0 + 2 * (1 - t) * t * ctrl + t**2 * p2)
        pts.append(seg)
        lane_prev = lane
    return np.concatenate(pts)


def trajectory(
    city: City, nodes: list[Node], rng: np.random.Generator, num_frames: int, dt_s: float, speed_mps: float
) -> EgoTrajectory:
    """Sample the route at `num_frames` frames `dt_s` apart at `speed_mps` (slower in turns)."""
    line = route_polyline(city, nodes, rng)
    seg = np.diff(line, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(heading, prepend=heading[0]))))
    curvature = turn / np.maximum(seg_len, 1e-6)
    # Time to traverse each polyline piece: slow down where it curves.
    speed = speed_mps / (1.0 + 12.0 * curvature)
    speed = np.convolve(speed, np.ones(9) / 9, mode="same")
    t_piece = seg_len / np.maximum(speed, 0.5)
    t_cum = np.concatenate([[0.0], np.cumsum(t_piece)])
    times = np.arange(num_frames) * dt_s
    times = np.minimum(times, t_cum[-1])
    x = np.interp(times, t_cum, line[:, 0])
    y = np.interp(times, t_cum, line[:, 1])
    s_cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.interp(times, t_cum, s_cum)
    # Heading from a short look-ahead along the line (smooth through the Bezier joins).
    xa = np.interp(s + 1.0, s_cum, line[:, 0]) - np.interp(s - 1.0, s_cum, line[:, 0])
    ya = np.interp(s + 1.0, s_cum, line[:, 1]) - np.interp(s - 1.0, s_cum, line[:, 1])
    return EgoTrajectory(np.stack([x, y], axis=1), np.arctan2(ya, xa), tuple(nodes))


_CAR_COLORS = (
    (0.75, 0.1, 0.1),
    (0.1, 0.2, 0.6),
    (0.85, 0.85, 0.85),
    (0.1, 0.1, 0.1),
    (0.5, 0.5, 0.55),
    (0.2, 0.45, 0.25),
    (0.9, 0.75, 0.2),
    (0.35, 0.2, 0.15),
)
_CLOTH_COLORS = (
    (0.2, 0.2, 0.5),
    (0.6, 0.1, 0.1),
    (0.15, 0.15, 0.15),
    (0.7, 0.7, 0.6),
    (0.2, 0.45, 0.3),
    (0.8, 0.5, 0.1),
)
_CATEGORY_SIZE = {
    "REGULAR_VEHICLE": ((4.2, 4.9), (1.8, 2.0), (1.45, 1.8)),
    "BOX_TRUCK": ((6.5, 8.0), (2.3, 2.5), (3.0, 3.4)),
    "BUS": ((11.5, 12.5), (2.5, 2.6), (3.0, 3.3)),
    "PEDESTRIAN": ((0.5, 0.7), (0.5, 0.7), (1.55, 1.9)),
    "BICYCLIST": ((1.7, 1.9), (0.6, 0.8), (1.6, 1.85)),
}


def random_size(category: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """A (length, width, height) drawn from the plausible range of an agent category."""
    lo_hi = _CATEGORY_SIZE[category]
    return (float(rng.uniform(*lo_hi[0])), float(rng.uniform(*lo_hi[1])), float(rng.uniform(*lo_hi[2])))


def make_agents(
    city: City, ego: EgoTrajectory, rng: np.random.Generator, dt_s: float, density: float
) -> list[Agent]:
    """Dynamic objects of one log: parked and moving vehicles, buses, pedestrians, cyclists.

    Agents whose path comes too close to the ego at any frame are dropped, so nothing drives through it.

    Args:
        city: the city.
        ego: the log's ego trajectory.
        rng: random source of this log.
        dt_s: frame period.
        density: multiplier of the number of agents.

    Returns:
        The agents.
    """
    n_frames = ego.xy_m.shape[0]
    times: NDArrayF64 = np.arange(n_frames, dtype=np.float64) * dt_s
    duration = float(times[-1]) if n_frames else 0.0
    # The kinds are drawn in this order: the generator's draws define the world's bytes.
    agents = _parked_agents(city, rng, density)
    agents += _moving_agents(city, rng, density, duration)
    agents += _pedestrians(city, rng, density, duration)
    return _clear_of_ego(agents, ego, times)


def _random_color(
    rng: np.random.Generator, palette: tuple[tuple[float, float, float], ...]
) -> tuple[float, float, float]:
    """A colour of `palette`, its brightness varied."""
    c = np.array(palette[int(rng.integers(len(palette)))]) * rng.uniform(0.85, 1.1)
    return (float(c[0]), float(min(c[1], 1.0)), float(min(c[2], 1.0)))


def _parked_agents(city: City, rng: np.random.Generator, density: float) -> list[Agent]:
    """Parked vehicles in kerbside slots: each log sees a different occupancy."""
    agents: list[Agent] = []
    occupied = rng.random(city.parking_slots.shape[0]) < 0.35 * min(density, 2.5)
    for k in np.flatnonzero(occupied):
        x, y, yaw = city.parking_slots[k]
        cat = "BOX_TRUCK" if rng.random() < 0.08 else "REGULAR_VEHICLE"
        agents.append(
            Agent(
                f"parked-{k}",
                cat,
                random_size(cat, rng),
                (float(x), float(y)),
                float(yaw + (math.pi if rng.random() < 0.1 else 0.0)),
                0.0,
                _random_color(rng, _CAR_COLORS),
                int(rng.integers(1 << 30)),
            )
        )
    return agents


def _moving_agents(city: City, rng: np.random.Generator, density: float, duration: float) -> list[Agent]:
    """Moving traffic along lanes: cars and buses, and cyclists near the kerb."""
    agents: list[Agent] = []
    streets = city.streets
    for idx in range(round(28 * density)):
        st = streets[int(rng.integers(len(streets)))]
        direction = 1 if rng.random() < 0.5 else -1
        r = rng.random()
        if r < 0.12:
            cat, across, speed = "BUS", _lane_offset(st, st.lanes_per_dir - 1), float(rng.uniform(6, 10))
        elif r < 0.25:
            cat, across, speed = "BICYCLIST", st.lanes_per_dir * LANE_WIDTH_M - 0.7, float(rng.uniform(3, 6))
        else:
            lane = int(rng.integers(st.lanes_per_dir))
            cat, across, speed = "REGULAR_VEHICLE", _lane_offset(st, lane), float(rng.uniform(6, 13))
        _add_mover(
            agents,
            st,
            direction,
            across,
            speed,
            cat,
            f"mover-{idx}",
            duration,
            rng,
            _random_color(rng, _CLOTH_COLORS if cat == "BICYCLIST" else _CAR_COLORS),
        )
    return agents


def _pedestrians(city: City, rng: np.random.Generator, density: float, duration: float) -> list[Agent]:
    """Pedestrians on the sidewalks, a quarter of them standing."""
    agents: list[Agent] = []
    streets = city.streets
    for idx in range(round(45 * density)):
        st = streets[int(rng.integers(len(streets)))]
        direction = 1 if rng.random() < 0.5 else -1
        side = 1.0 if rng.random() < 0.5 else -1.0
        across = side * (st.half_width_m + 1.7 + float(rng.uniform(-0.5, 0.5))) * st.right_sign(direction)
        speed = 0.0 if rng.random() < 0.25 else float(rng.uniform(0.9, 1.7))
        _add_mover(
            agents,
            st,
            direction,
            across / st.right_sign(direction),
            speed,
            "PEDESTRIAN",
            f"pedestrian-{idx}",
            duration,
            rng,
            _random_color(rng, _CLOTH_COLORS),
        )
    return agents


def _clear_of_ego(agents: list[Agent], ego: EgoTrajectory, times: NDArrayF64) -> list[Agent]:
    """The agents that never come within half their length plus 4 m of the ego."""
    kept = []
    for ag in agents:
        gap = np.linalg.norm(ag.positions(times) - ego.xy_m, axis=1).min()
        if gap > 0.5 * ag.size_m[0] + 4.0:
            kept.append(ag)
    return kept


def _add_mover(
    agents: list[Agent],
    st: Street,
    direction: int,
    across_right_m: float,
    speed: float,
    category: str,
    key: str,
    duration: float,
    rng: np.random.Generator,
    color: tuple[float, float, float],
) -> None:
    """An agent moving along `st` in `direction`, `across_right_m` to the right of its centre line."""
    travel = speed * duration
    lo, hi = st.start_m - st.half_width_m, st.end_m + st.half_width_m
    a0 = float(rng.uniform(lo, max(lo + 1.0, hi - travel)))
    if direction < 0:
        a0 = lo + hi - a0
    xy = st.to_xy(a0, st.right_sign(direction) * across_right_m)
    u = st.unit(direction)
    agents.append(
        Agent(
            key,
            category,
            random_size(category, rng),
            (float(xy[0]), float(xy[1])),
            math.atan2(u[1], u[0]),
            speed,
            color,
            int(rng.integers(1 << 30)),
        )
    )


def agent_boxes(agents: list[Agent], time_s: float, id_base: int = 5_000_000) -> BoxSet:
    """Boxes of every agent at `time_s`: vehicles as body + cabin, people as legs, torso and head."""
    b = BoxBuilder()
    t = np.array([time_s], dtype=np.float64)
    for k, ag in enumerate(agents):
        ((x, y),) = ag.positions(t)
        oid = id_base + k
        if ag.category == "REGULAR_VEHICLE":
            _add_car(b, ag, x, y, oid)
        elif ag.category == "BOX_TRUCK":
            _add_box_truck(b, ag, x, y, oid)
        elif ag.category == "BUS":
            _add_bus(b, ag, x, y, oid)
        elif ag.category == "PEDESTRIAN":
            _add_pedestrian(b, ag, x, y, oid)
        else:
            _add_cyclist(b, ag, x, y, oid)
    return b.build()


def _add_car(b: BoxBuilder, ag: Agent, x: float, y: float, oid: int) -> None:
    """A car at (x, y): its body, and the cabin on it a little behind the middle."""
    length, width, height = ag.size_m
    yaw = ag.heading_rad
    c, s = math.cos(yaw), math.sin(yaw)
    cls = scene.CLASS_ID["vehicle"]
    body_h = 0.58 * height
    b.add(
        (x, y, 0.15 + (body_h - 0.15) / 2),
        (length, width, body_h - 0.15),
        yaw,
        scene.MAT_CAR_BODY,
        cls,
        ag.color,
        ag.seed,
        oid,
    )
    cab_l = 0.55 * length
    off = -0.05 * length
    b.add(
        (x + off * c, y + off * s, body_h + (height - body_h) / 2),
        (cab_l, 0.9 * width, height - body_h),
        yaw,
        scene.MAT_CAR_CABIN,
        cls,
        ag.color,
        ag.seed + 1,
        oid,
    )


def _add_box_truck(b: BoxBuilder, ag: Agent, x: float, y: float, oid: int) -> None:
    """A box truck at (x, y): the cab in front, the cargo box behind it."""
    length, width, height = ag.size_m
    yaw = ag.heading_rad
    c, s = math.cos(yaw), math.sin(yaw)
    cls = scene.CLASS_ID["vehicle"]
    cab_l = 2.0
    fx = 0.5 * length - cab_l / 2
    b.add(
        (x + fx * c, y + fx * s, 0.2 + (0.75 * height - 0.2) / 2),
        (cab_l, width, 0.75 * height - 0.2),
        yaw,
        scene.MAT_CAR_CABIN,
        cls,
        ag.color,
        ag.seed,
        oid,
    )
    bx = -cab_l / 2
    b.add(
        (x + bx * c, y + bx * s, 0.3 + (height - 0.3) / 2),
        (length - cab_l, width, height - 0.3),
        yaw,
        scene.MAT_CONCRETE,
        cls,
        (0.85, 0.85, 0.82),
        ag.seed + 1,
        oid,
    )


def _add_bus(b: BoxBuilder, ag: Agent, x: float, y: float, oid: int) -> None:
    """A bus at (x, y): one box above the wheels."""
    length, width, height = ag.size_m
    b.add(
        (x, y, 0.25 + (height - 0.25) / 2),
        (length, width, height - 0.25),
        ag.heading_rad,
        scene.MAT_BUS,
        scene.CLASS_ID["bus"],
        ag.color,
        ag.seed,
        oid,
    )


def _add_pedestrian(b: BoxBuilder, ag: Agent, x: float, y: float, oid: int) -> None:
    """A pedestrian at (x, y): legs, torso and head."""
    height = ag.size_m[2]
    yaw = ag.heading_rad
    cls = scene.CLASS_ID["pedestrian"]
    legs = 0.48 * height
    torso = 0.36 * height
    b.add((x, y, legs / 2), (0.3, 0.4, legs), yaw, scene.MAT_CLOTH, cls, (0.15, 0.15, 0.2), ag.seed, oid)
    b.add(
        (x, y, legs + torso / 2),
        (0.32, 0.5, torso),
        yaw,
        scene.MAT_CLOTH,
        cls,
        ag.color,
        ag.seed + 1,
        oid,
    )
    head = height - legs - torso
    b.add(
        (x, y, legs + torso + head / 2),
        (0.22, 0.2, head),
        yaw,
        scene.MAT_SKIN,
        cls,
        (0.78, 0.6, 0.48),
        ag.seed + 2,
        oid,
    )


def _add_cyclist(b: BoxBuilder, ag: Agent, x: float, y: float, oid: int) -> None:
    """A cyclist at (x, y): the bicycle, the rider's torso and head."""
    length, _, height = ag.size_m
    yaw = ag.heading_rad
    cls = scene.CLASS_ID["cyclist"]
    b.add((x, y, 0.5), (length, 0.12, 1.0), yaw, scene.MAT_METAL, cls, (0.15, 0.15, 0.17), ag.seed, oid)
    b.add((x, y, 1.0 + 0.28), (0.45, 0.5, 0.56), yaw, scene.MAT_CLOTH, cls, ag.color, ag.seed + 1, oid)
    head = max(0.15, height - 1.56)
    b.add(
        (x, y, 1.56 + head / 2),
        (0.22, 0.2, head),
        yaw,
        scene.MAT_SKIN,
        cls,
        (0.78, 0.6, 0.48),
        ag.seed + 2,
        oid,
    )


__all__ = [
    "PARKING_WIDTH_M",
    "SIDEWALK_WIDTH_M",
    "Agent",
    "EgoTrajectory",
    "agent_boxes",
    "make_agents",
    "plan_route",
    "random_size",
    "trajectory",
]
