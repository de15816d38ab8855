"""How each log sees the scheduled changes: the city as it is at the log's start, and their ground truth.

`world/changes.py` places the changes; this module applies them per log (boxes added, ground repainted
through a lookup override, the vector map's divider cut, agents kept clear) and describes them for
`world.json`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from priormap_apps.world.changes import (
    NEAR_M,
    DividerCut,
    RepaintedGround,
    WorldChange,
    ego_path,
    rect_distance,
    tile_keys,
)
from priormap_apps.world.city import City
from priormap_apps.world.scene import BoxSet

if TYPE_CHECKING:
    from priormap_apps.world.generate import LogPlan


def _cut_lane(lane: dict[str, Any], axis: int, cuts: tuple[float, float]) -> list[dict[str, Any]]:
    """A straight lane segment in three pieces, cut where its boundaries reach `cuts` along `axis`."""
    key = "xy"[axis]

    def at(line: list[dict[str, float]], a: float) -> dict[str, float]:
        p, q = line[0], line[-1]
        f = (a - p[key]) / (q[key] - p[key])
        return {
            "x": round(p["x"] + f * (q["x"] - p["x"]), 3),
            "y": round(p["y"] + f * (q["y"] - p["y"]), 3),
            "z": 0.0,
        }

    ahead = lane["left_lane_boundary"][-1][key] > lane["left_lane_boundary"][0][key]
    a, b = cuts if ahead else cuts[::-1]
    pieces = []
    for side in ("left_lane_boundary", "right_lane_boundary"):
        line = lane[side]
        pieces.append([[line[0], at(line, a)], [at(line, a), at(line, b)], [at(line, b), line[-1]]])
    return [
        {**lane, "left_lane_boundary": left, "right_lane_boundary": right}
        for left, right in zip(pieces[0], pieces[1], strict=True)
    ]


def cut_divider(vector_map: dict[str, Any], cut: DividerCut) -> dict[str, Any]:
    """The vector map with the centre line of one street segment unmarked over `cut.along_m`.

    Every lane of the segment (both directions) is split in three at the stretch's ends, so neighbours keep
    matching extents; the middle pieces that border the centre line get mark type NONE there, which map
    ground truth skips. The first piece keeps the lane's id (connectors leading into it stay right).
    """
    key, across_key = "xy"[cut.axis], "xy"[1 - cut.axis]
    lo, hi = cut.along_m
    lanes: dict[str, dict[str, Any]] = vector_map["lane_segments"]

    def on_segment(lane: dict[str, Any]) -> bool:
        line = lane["left_lane_boundary"]
        along = [p[key] for p in line]
        across = [p[across_key] for p in line]
        return (
            not lane["is_intersection"]
            and min(along) < lo
            and max(along) > hi
            and max(abs(a - cut.coord_m) for a in across) < cut.half_width_m
        )

    split = [k for k, lane in lanes.items() if on_segment(lane)]
    next_id = max(int(k) for k in lanes) + 1
    ids = {k: [int(k), next_id + 2 * n, next_id + 2 * n + 1] for n, k in enumerate(split)}
    out: dict[str, dict[str, Any]] = {}
    renamed = {int(k): v[2] for k, v in ids.items()}  # connectors after a split lane follow its last piece
    for k, lane in lanes.items():
        if k not in ids:
            preds = [renamed.get(p, p) for p in lane["predecessors"]]
            out[k] = lane if preds == lane["predecessors"] else {**lane, "predecessors": preds}
            continue
        centre = abs(lane["left_lane_boundary"][0][across_key] - cut.coord_m) < 1e-3
        pid = ids[k]
        for q, piece in enumerate(_cut_lane(lane, cut.axis, (lo, hi))):
            nbr = {
                s: (None if lane[s] is None else ids[str(lane[s])][q])
                for s in ("left_neighbor_id", "right_neighbor_id")
            }
            piece.update(
                id=pid[q],
                successors=lane["successors"] if q == 2 else [pid[q + 1]],
                predecessors=lane["predecessors"] if q == 0 else [pid[q - 1]],
                **nbr,
            )
            if q == 1 and centre:
                piece["left_lane_mark_type"] = "NONE"
            out[str(pid[q])] = piece
    return {**vector_map, "lane_segments": out}


def city_with(city: City, present: Sequence[WorldChange]) -> City:
    """The city with `present` changes made (the city itself if there are none)."""
    if not present:
        return city
    g = city.ground
    patches = tuple(c.repaint for c in present if c.repaint is not None)
    ground = RepaintedGround(g.materials, g.x0_m, g.y0_m, g.res_m, patches) if patches else g
    vector_map = city.vector_map
    for c in present:
        if c.divider is not None:
            vector_map = cut_divider(vector_map, c.divider)
    return dataclasses.replace(
        city,
        ground=ground,
        boxes=BoxSet.concat([city.boxes, *(c.boxes for c in present)]),
        static_objects=city.static_objects + tuple(o for c in present for o in c.annotated),
        vector_map=vector_map,
    )


def _present(changes: Sequence[WorldChange], plan: LogPlan) -> list[WorldChange]:
    return [c for c in changes if c.present(plan.index, int(plan.timestamps_ns[0]))]


def city_views(city: City, changes: Sequence[WorldChange], plans: Sequence[LogPlan]) -> list[City]:
    """The city as each log sees it at its start; logs that see the same changes share one view."""
    views: dict[tuple[str, ...], City] = {}
    out = []
    for plan in plans:
        present = _present(changes, plan)
        key = tuple(c.change_id for c in present)
        if key not in views:
            views[key] = city_with(city, present)
        out.append(views[key])
    return out


def clear_agents(plan: LogPlan, changes: Sequence[WorldChange]) -> LogPlan:
    """The plan without the agents that would stand in or drive through a change's keep-clear area."""
    areas = [
        c.keep_clear_xy_m
        for c in changes
        if c.keep_clear_xy_m is not None
        and (c.clear_in_all_logs or c.present(plan.index, int(plan.timestamps_ns[0])))
    ]
    if not areas:
        return plan
    duration_s = float(plan.timestamps_ns[-1] - plan.timestamps_ns[0]) * 1e-9
    times = np.append(np.arange(0.0, duration_s, 0.1), duration_s)
    kept = []
    for ag in plan.agents:
        xy = ag.positions(times)
        reach = 0.5 * float(np.hypot(ag.size_m[0], ag.size_m[1])) + 0.3
        if all(rect_distance(xy, a).min() > reach for a in areas):
            kept.append(ag)
    return plan if len(kept) == len(plan.agents) else dataclasses.replace(plan, agents=tuple(kept))


def describe_changes(changes: Sequence[WorldChange], plans: Sequence[LogPlan]) -> list[dict[str, Any]]:
    """The `changes` list of world.json; log ids are those of `plans` (the logs written).

    `logs_changed` and `logs_original` split the logs that drive near a change (their ego passes within
    `NEAR_M` of its region) by the state they see.
    """
    paths = [ego_path(p.ego.xy_m) for p in plans]
    out = []
    for c in changes:
        near = [
            p
            for p, path in zip(plans, paths, strict=True)
            if rect_distance(path, c.region_xy_m).min() <= NEAR_M
        ]
        changed = [p.log_id for p in near if _present([c], p)]
        out.append(
            {
                "change_id": c.change_id,
                "kind": c.kind,
                "region_xy_m": [[round(float(x), 3), round(float(y), 3)] for x, y in c.region_xy_m],
                "from_time_ns": c.from_time_ns,
                "present_in_logs": None
                if c.present_in_logs is None
                else [p.log_id for p in plans if p.index in c.present_in_logs],
                "tile_keys": [list(k) for k in tile_keys(c.region_xy_m)],
                "logs_changed": changed,
                "logs_original": [p.log_id for p in near if p.log_id not in changed],
            }
        )
    return out
