"""The city's AV2 vector map: lane segments with their connectors, pedestrian crossings, drivable areas."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priormap.typing import NDArrayF64
from priormap_apps.world.streets import CROSSWALK_LENGTH_M, LANE_WIDTH_M, IdGen, Street, crossings

# (street axis, street index, node index along, direction, lane j) of a lane's end at a node.
_LaneEnd = tuple[int, int, int, int, int]


@dataclass
class _VectorMap:
    """The map being built: its elements by id, and the lanes that meet at each street node."""

    lane_id: IdGen = field(default_factory=lambda: IdGen(10_000_000))
    crossing_id: IdGen = field(default_factory=lambda: IdGen(20_000_000))
    area_id: IdGen = field(default_factory=lambda: IdGen(30_000_000))
    lanes: dict[int, dict[str, Any]] = field(default_factory=dict)
    crossings: dict[int, dict[str, Any]] = field(default_factory=dict)
    areas: dict[int, dict[str, Any]] = field(default_factory=dict)
    # Lane id of the segment that *ends* at a node ("incoming") or *starts* at it ("outgoing").
    incoming: dict[_LaneEnd, int] = field(default_factory=dict)
    outgoing: dict[_LaneEnd, int] = field(default_factory=dict)
    entry_pts: dict[int, tuple[NDArrayF64, NDArrayF64]] = field(default_factory=dict)  # (end point, unit dir)
    exit_pts: dict[int, tuple[NDArrayF64, NDArrayF64]] = field(
        default_factory=dict
    )  # (start point, unit dir)

    def to_json(self) -> dict[str, Any]:
        """The `log_map_archive` content."""
        return {
            "pedestrian_crossings": {str(k): v for k, v in self.crossings.items()},
            "lane_segments": {str(k): v for k, v in self.lanes.items()},
            "drivable_areas": {str(k): v for k, v in self.areas.items()},
        }


def _point(xy: NDArrayF64) -> dict[str, float]:
    return {"x": round(float(xy[0]), 3), "y": round(float(xy[1]), 3), "z": 0.0}


def _polyline(xy: NDArrayF64) -> list[dict[str, float]]:
    return [_point(p) for p in xy]


def _centre_mark(st: Street) -> str:
    return "DOUBLE_SOLID_YELLOW" if st.lanes_per_dir >= 2 else "DASHED_YELLOW"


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


def build_vector_map(x_streets: tuple[Street, ...], y_streets: tuple[Street, ...]) -> dict[str, Any]:
    """AV2 vector map: lane segments (with connectors), crossings and drivable areas."""
    vm = _VectorMap()
    for axis, streets, others in ((0, y_streets, x_streets), (1, x_streets, y_streets)):
        for si, st in enumerate(streets):
            cr = crossings(st, others)
            for k in range(len(cr) - 1):
                _add_segment(vm, axis, si, st, k, (cr[k][0] + cr[k][1], cr[k + 1][0] - cr[k + 1][1]))
    for i, xs in enumerate(x_streets):
        for j, ys in enumerate(y_streets):
            _add_intersection(vm, i, xs, j, ys)
    return vm.to_json()


def _add_segment(vm: _VectorMap, axis: int, si: int, st: Street, k: int, span: tuple[float, float]) -> None:
    """The drivable area, the two crossings and the lanes of street `si` between its nodes k and k + 1."""
    s0, s1 = span
    hw = st.half_width_m
    corners = st.to_xy(np.array([s0, s1, s1, s0]), np.array([-hw, -hw, hw, hw]))
    vm.areas[vm.area_id()] = {"area_boundary": _polyline(corners), "id": vm.area_id.next}
    for cs in (s0, s1 - CROSSWALK_LENGTH_M):
        e1 = st.to_xy(np.array([cs, cs]), np.array([-hw, hw]))
        e2 = st.to_xy(np.array([cs + CROSSWALK_LENGTH_M] * 2), np.array([-hw, hw]))
        vm.crossings[vm.crossing_id()] = {
            "edge1": _polyline(e1),
            "edge2": _polyline(e2),
            "id": vm.crossing_id.next,
        }
    for direction in (1, -1):
        _add_segment_lanes(vm, axis, si, st, k, span, direction)


def _add_segment_lanes(
    vm: _VectorMap, axis: int, si: int, st: Street, k: int, span: tuple[float, float], direction: int
) -> None:
    """The lanes of one direction of travel on a street segment, noted at the nodes they meet."""
    s0, s1 = span
    n = st.lanes_per_dir
    rs = st.right_sign(direction)
    along = np.array([s0, s1]) if direction == 1 else np.array([s1, s0])
    ids = [vm.lane_id() for _ in range(n)]
    for j in range(n):
        left = st.to_xy(along, rs * j * LANE_WIDTH_M)
        right = st.to_xy(along, rs * (j + 1) * LANE_WIDTH_M)
        lid = ids[j]
        vm.lanes[lid] = {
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
        vm.outgoing[(axis, si, start_node, direction, j)] = lid
        vm.incoming[(axis, si, end_node, direction, j)] = lid
        vm.exit_pts[lid] = (centre[0], u)
        vm.entry_pts[lid] = (centre[1], u)


def _add_intersection(vm: _VectorMap, i: int, xs: Street, j: int, ys: Street) -> None:
    """The square where x-street `i` crosses y-street `j`, and the connector lanes across it."""
    cx, cy = xs.coord_m, ys.coord_m
    wx, wy = xs.half_width_m, ys.half_width_m
    sq = np.array([[cx - wx, cy - wy], [cx + wx, cy - wy], [cx + wx, cy + wy], [cx - wx, cy + wy]])
    vm.areas[vm.area_id()] = {"area_boundary": _polyline(sq), "id": vm.area_id.next}
    # Approaches: (axis, street index, node index along that street, street).
    approaches = ((0, j, i, ys), (1, i, j, xs))
    for a_in, s_in, node_in, st_in in approaches:
        for d_in in (1, -1):
            for a_out, s_out, node_out, st_out in approaches:
                for d_out in (1, -1):
                    if a_in == a_out and d_in != d_out:
                        continue  # no U-turns
                    straight = a_in == a_out
                    for q_in, q_out in _turn_lanes(st_in, d_in, st_out, d_out, straight):
                        src = vm.incoming.get((a_in, s_in, node_in, d_in, q_in))
                        dst = vm.outgoing.get((a_out, s_out, node_out, d_out, q_out))
                        if src is None or dst is None:
                            continue
                        _add_connector(vm, src, dst, straight)


def _turn_lanes(
    st_in: Street, d_in: int, st_out: Street, d_out: int, straight: bool
) -> list[tuple[int, int]]:
    """(lane in, lane out) pairs joined by connectors from one approach to one exit."""
    if straight:
        return [(q, q) for q in range(st_in.lanes_per_dir)]
    u_in, u_out = st_in.unit(d_in), st_out.unit(d_out)
    cross = u_in[0] * u_out[1] - u_in[1] * u_out[0]
    if cross < 0:  # right turn: outermost lanes
        return [(st_in.lanes_per_dir - 1, st_out.lanes_per_dir - 1)]
    return [(0, 0)]  # left turn: innermost lanes


def _add_connector(vm: _VectorMap, src: int, dst: int, straight: bool) -> None:
    """An intersection lane from the end of lane `src` to the start of lane `dst`."""
    p0, u0 = vm.entry_pts[src]
    p2, u2 = vm.exit_pts[dst]
    if straight:
        centre = np.stack([p0, p2])
    else:
        # Control point: where the two lane centre lines cross.
        mat = np.stack([u0, -u2], axis=1)
        ab = np.linalg.solve(mat, p2 - p0)
        centre = _bezier(p0, p0 + ab[0] * u0, p2)
    cid = vm.lane_id()
    vm.lanes[cid] = {
        "id": cid,
        "is_intersection": True,
        "lane_type": "VEHICLE",
        "left_lane_boundary": _polyline(_offset_polyline(centre, LANE_WIDTH_M / 2)),
        "left_lane_mark_type": "NONE",
        "right_lane_boundary": _polyline(_offset_polyline(centre, -LANE_WIDTH_M / 2)),
        "right_lane_mark_type": "NONE",
        "successors": [dst],
        "predecessors": [src],
        "right_neighbor_id": None,
        "left_neighbor_id": None,
    }
    vm.lanes[src]["successors"].append(cid)
    vm.lanes[dst]["predecessors"].append(cid)
