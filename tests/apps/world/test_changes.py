"""Scheduled changes between drives (`--changes`): world.json's ground truth matches what each log sees."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box

from priormap.data.mapgt import extract_map_geometries, find_map_file, load_vector_map
from priormap.geometry import SE3
from priormap_apps.cli.main import main
from priormap_apps.world import scene
from priormap_apps.world.change_views import city_views
from priormap_apps.world.changes import KINDS, NEAR_M, RepaintedGround, WorldChange
from priormap_apps.world.city import City, build_city
from priormap_apps.world.generate import (
    LogPlan,
    WorldConfig,
    _frame_boxes,
    generate_world,
    plan_world,
    track_uuid,
    world_description,
)
from priormap_apps.world.scene import BoxSet
from tests.support.worlds import CHANGED_WORLD

CHANGED = CHANGED_WORLD
Planned = tuple[City, list[LogPlan], tuple[WorldChange, ...], list[City]]


@pytest.fixture(scope="module")
def changed_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("changes") / "w"
    generate_world(CHANGED, out)
    return out


@pytest.fixture(scope="module")
def planned() -> Planned:
    city = build_city(CHANGED.city, CHANGED.seed)
    plans, changes = plan_world(city, CHANGED)
    return city, plans, changes, city_views(city, changes, plans)


def _desc(world: Path) -> dict[str, Any]:
    desc: dict[str, Any] = json.loads((world / "world.json").read_text())
    return desc


def _change(world: Path, kind: str) -> dict[str, Any]:
    """The world.json entry of the change of `kind`, checked to be seen in either state by some log."""
    changes = _desc(world)["changes"]
    assert isinstance(changes, list)
    change: dict[str, Any] = next(c for c in changes if c["kind"] == kind)
    assert change["logs_changed"] and change["logs_original"]
    return change


def _log_dir(world: Path, log_id: str) -> Path:
    return next(p for p in world.glob(f"*/{log_id}") if p.is_dir())


def _annotations_city(world: Path, log_id: str) -> pd.DataFrame:
    """The log's cuboids with their centres in the city frame (columns `x`, `y`)."""
    log_dir = _log_dir(world, log_id)
    ann = pd.read_feather(log_dir / "annotations.feather")
    poses = pd.read_feather(log_dir / "city_SE3_egovehicle.feather")
    ann = ann.merge(poses, on="timestamp_ns", suffixes=("", "_ego"))
    yaw = 2 * np.arctan2(ann["qz_ego"], ann["qw_ego"])  # planar poses
    ann["x"] = ann["tx_m_ego"] + np.cos(yaw) * ann["tx_m"] - np.sin(yaw) * ann["ty_m"]
    ann["y"] = ann["ty_m_ego"] + np.sin(yaw) * ann["tx_m"] + np.cos(yaw) * ann["ty_m"]
    return ann


def _inside(ann: pd.DataFrame, region: Polygon) -> pd.DataFrame:
    grown = region.buffer(0.01)
    return ann[[grown.contains(Point(x, y)) for x, y in zip(ann["x"], ann["y"], strict=True)]]


def _found(boxes: BoxSet, wanted: BoxSet) -> np.ndarray:
    """Per box of `wanted`, whether `boxes` holds a box with its centre and size."""
    same = np.isclose(boxes.center_m[:, None], wanted.center_m[None]) & np.isclose(
        boxes.half_m[:, None], wanted.half_m[None]
    )
    return np.asarray(same.all(axis=2).any(axis=0))


def test_world_json_lists_each_kind_with_the_logs_that_see_either_state(changed_world: Path) -> None:
    desc = _desc(changed_world)
    changes, logs = desc["changes"], desc["logs"]
    assert isinstance(changes, list) and isinstance(logs, list)
    assert sorted(c["kind"] for c in changes) == sorted(KINDS)
    assert desc["classes"] == {
        str(k): v for k, v in {**scene.CLASS_NAMES, **scene.CHANGE_CLASS_NAMES}.items()
    }
    starts = {log["log_id"]: log["start_timestamp_ns"] for log in logs}
    drives = {
        log["log_id"]: LineString(
            pd.read_feather(_log_dir(changed_world, log["log_id"]) / "city_SE3_egovehicle.feather")[
                ["tx_m", "ty_m"]
            ].to_numpy()
        )
        for log in logs
    }
    for c in changes:
        region = Polygon(c["region_xy_m"])
        assert region.area > 0.5 and region.exterior.is_ccw, c["change_id"]
        cx, cy = region.centroid.coords[0]
        assert [math.floor(cx / 50), math.floor(cy / 50)] in c["tile_keys"]
        assert all(
            box(tx * 50, ty * 50, tx * 50 + 50, ty * 50 + 50).intersects(region) for tx, ty in c["tile_keys"]
        )
        near = {lid for lid, line in drives.items() if line.distance(region) <= NEAR_M}
        changed, original = set(c["logs_changed"]), set(c["logs_original"])
        # Both states are seen (so a detector can be scored), and the two lists split the nearby logs.
        assert changed and original and not changed & original and changed | original == near, c["change_id"]
        if c["kind"] == "parked_row":
            assert c["from_time_ns"] is None
            assert changed <= set(c["present_in_logs"]) and not original & set(c["present_in_logs"])
        else:
            assert c["present_in_logs"] is None
            assert all(starts[lid] >= c["from_time_ns"] for lid in changed)
            assert all(starts[lid] < c["from_time_ns"] for lid in original)


def test_a_barrier_is_annotated_only_after_its_date(changed_world: Path) -> None:
    c = _change(changed_world, "barrier")
    region = Polygon(c["region_xy_m"])
    for lid in c["logs_changed"]:
        ann = _annotations_city(changed_world, lid)
        cones = ann[ann["category"].isin(["CONSTRUCTION_CONE", "CONSTRUCTION_BARREL"])]
        assert track_uuid(lid, f"{c['change_id']}-1") in set(cones["track_uuid"])
        assert cones["track_uuid"].nunique() >= 8 and len(_inside(cones, region)) == len(cones)
    for lid in c["logs_original"]:
        ann = pd.read_feather(_log_dir(changed_world, lid) / "annotations.feather")
        assert not ann["category"].str.startswith("CONSTRUCTION").any()


def test_a_new_building_is_in_the_frame_boxes_only_after_its_date(
    changed_world: Path, planned: Planned
) -> None:
    _, plans, changes, views = planned
    c = _change(changed_world, "building")
    (change,) = (ch for ch in changes if ch.kind == "building")
    by_id = {p.log_id: p for p in plans}
    for lid, seen in [(lid, True) for lid in c["logs_changed"]] + [
        (lid, False) for lid in c["logs_original"]
    ]:
        plan = by_id[lid]
        found = _found(
            _frame_boxes(views[plan.index], plan, 0, plan.city_T_ego(0).translation[:2]), change.boxes
        )
        assert found.all() if seen else not found.any(), lid


def test_a_removed_divider_is_road_and_missing_from_the_map_after_its_date(
    changed_world: Path, planned: Planned
) -> None:
    city, plans, _, views = planned
    c = _change(changed_world, "divider_removed")
    region = np.array(c["region_xy_m"])
    by_id = {p.log_id: p for p in plans}
    before, after = by_id[c["logs_original"][0]], by_id[c["logs_changed"][0]]
    # Ground material where the renderer looks it up: paint before, plain asphalt after; unchanged around.
    xs = np.linspace(region[:, 0].min() + 0.01, region[:, 0].max() - 0.01, 400)
    ys = np.linspace(region[:, 1].min() + 0.01, region[:, 1].max() - 0.01, 12)
    x, y = (a.ravel() for a in np.meshgrid(xs, ys))
    old, new = views[before.index].ground.lookup(x, y), views[after.index].ground.lookup(x, y)
    assert np.isin(old, [scene.GM_PAINT_YELLOW, scene.GM_PAINT_WHITE]).any()
    assert set(np.unique(new)) == {scene.GM_ASPHALT}
    assert isinstance(views[after.index].ground, RepaintedGround)
    assert views[after.index].ground.materials is city.ground.materials  # looked up, never copied
    ring = np.concatenate([x - 40.0, x + 40.0]), np.concatenate([y - 2.0, y + 2.0])
    assert np.array_equal(views[after.index].ground.lookup(*ring), city.ground.lookup(*ring))
    # Map ground truth (the protocol's dividers, from each log's own vector map) has the stretch only before.
    long_axis = int(np.ptp(region[:, 1]) > np.ptp(region[:, 0]))
    centre = region.mean(axis=0)
    city_T_ego = SE3.from_yaw(long_axis * math.pi / 2, np.array([centre[0], centre[1], 0.0]))
    local = affinity.rotate(
        affinity.translate(Polygon(region), -centre[0], -centre[1]), -90.0 * long_axis, origin=(0, 0)
    )
    length = float(np.ptp(region[:, long_axis]))
    covered = []
    for plan in (before, after):
        avm = load_vector_map(find_map_file(_log_dir(changed_world, plan.log_id)))
        dividers = extract_map_geometries(avm, city_T_ego)["divider"]
        covered.append(sum(LineString(d.coords).intersection(local.buffer(0.05)).length for d in dividers))
        lanes = json.loads(find_map_file(_log_dir(changed_world, plan.log_id)).read_text())["lane_segments"]
        linked = {i for lane in lanes.values() for i in lane["successors"] + lane["predecessors"]}
        assert linked <= {int(k) for k in lanes}  # the split lanes keep a valid lane graph
    assert covered[0] > 0.9 * length and covered[1] < 0.2


def test_a_parked_row_appears_only_in_its_logs(changed_world: Path, planned: Planned) -> None:
    _, plans, changes, views = planned
    c = _change(changed_world, "parked_row")
    (change,) = (ch for ch in changes if ch.kind == "parked_row")
    region = Polygon(c["region_xy_m"])
    present = set(c["present_in_logs"])
    assert {p.log_id for p in plans if p.index in (change.present_in_logs or ())} == present
    for plan in plans:  # the boxes: in the city as the listed logs see it, only
        found = _found(views[plan.index].boxes, change.boxes)
        assert found.all() if plan.log_id in present else not found.any(), plan.log_id
    for lid in c["logs_changed"]:  # the cuboids: the row, parked in its slots
        ann = _annotations_city(changed_world, lid)
        row = ann[ann["track_uuid"].isin({track_uuid(lid, f"{c['change_id']}-{q}") for q in range(6)})]
        assert 3 <= row["track_uuid"].nunique() <= 6 and len(_inside(row, region)) == len(row)
        assert set(row["category"]) == {"REGULAR_VEHICLE"}
    for lid in c["logs_original"]:  # elsewhere the slots are free: no other log parks there either
        assert _inside(_annotations_city(changed_world, lid), region).empty


def test_without_changes_world_json_is_as_before(changed_world: Path, tmp_path: Path) -> None:
    cfg = dataclasses.replace(CHANGED, changes=False)
    city = build_city(cfg.city, cfg.seed)
    plans, changes = plan_world(city, cfg)
    off = world_description(cfg, city, plans)
    assert changes == () and "changes" not in off and "changes" not in off["config"]
    assert off["classes"] == {str(k): v for k, v in scene.CLASS_NAMES.items()}
    fields = {f.name for f in dataclasses.fields(WorldConfig)} - {"changes"}
    assert set(off["config"]) == fields
    # The same drives with or without changes; only the change list, its classes and the flag differ.
    on = _desc(changed_world)
    assert on["config"] == {**off["config"], "changes": True}
    skip = {"changes", "classes", "config", "written_logs"}
    assert {k: v for k, v in on.items() if k not in skip} == {k: v for k, v in off.items() if k not in skip}
    # The CLI switches changes on; `world show` reads such a world's config back.
    out = tmp_path / "cli"
    args = ["--out", str(out), "--num-logs", "1", "--frames", "1", "--width", "16", "--workers", "1"]
    assert main(["world", "generate", *args, "--changes"]) == 0
    assert {c["kind"] for c in _desc(out)["changes"]} == set(KINDS)
    assert main(["world", "show", "--world", str(changed_world), "--out", str(tmp_path / "bev.png")]) == 0


def test_a_dated_change_keeps_two_near_logs_on_each_side_where_the_logs_allow() -> None:
    # Ten near logs, the first three blocked (their egos would run into the change): the date must fall
    # after log 2 and leave at least two logs after it; with three near logs one side can hold only one.
    from priormap_apps.world.changes import PERSISTENCE_LOGS, _Scored, _timing

    region = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    change = WorldChange("barrier-0", "barrier", region, None, None, BoxSet.empty())
    starts = [1000 * i for i in range(10)]
    rng = np.random.default_rng(0)
    wide = _Scored(0, change, list(range(10)), {0, 1, 2})
    assert wide.balance == 5 and PERSISTENCE_LOGS == 2  # the split after log 4
    for _ in range(50):
        from_time, _present = _timing(wide, starts, rng)
        assert from_time is not None
        before = sum(s < from_time for s in starts)
        assert before >= 3 and 10 - before >= PERSISTENCE_LOGS
    narrow = _Scored(0, change, [0, 1, 2], set())
    assert narrow.balance == 1
    times = {_timing(narrow, starts, rng)[0] for _ in range(50)}
    assert times == {500, 1500}  # either split: one side holds a single log
