"""A second drive's verdict on an earlier change record, on the exact-geometry street of `test_changes`.

Drive A found a change against the old prior; the prior drive B is compared with is the map after A
(A's layer in it, the voxels A contradicted dropped, as a vehicle reads it). B either shows what A saw
(the verdict confirms A's cells) or what was there before (it refutes them).
"""

from __future__ import annotations

import dataclasses
import json
import urllib.request

import numpy as np

from priormap.changes import KIND_ADDED, KIND_APPEARANCE, KIND_REMOVED, ChangeVerdict, TileChange
from priormap.errors import FailedPrecondition
from priormap.mapformat import TileKey, TraversalMeta
from priormap_client import MapTileClient
from priormap_client.errors import ServiceUnavailable
from priormap_mapbuilder.builder import LayerWriter
from priormap_mapbuilder.changes import ChangeConfig, PriorPoints, merge_layers, view_depth
from priormap_mapbuilder.confirmation import EarlierRecord, judge_records, view_counts
from priormap_mapbuilder.pipeline import BuiltTraversal, StageCounts
from tests.services.mapbuilder.test_changes import (
    BOX,
    CITY,
    K,
    _box_cells,
    _camera,
    _changes,
    _raycast,
    _scene,
    _tiles,
    _views,
)
from tests.support.procs import MapTileProcess


def _record(doc, kind: int) -> list[EarlierRecord]:
    """A's record, keeping the cells of one kind (and the voxels it contradicted)."""
    out = []
    for change in doc.tiles:
        keep = (change.kinds & kind) != 0
        if keep.any():
            cells, kinds = change.cells[keep], change.kinds[keep]
            trimmed = TileChange(change.tile, cells, kinds, change.contradicted_voxels, change.observed_cells)
            out.append(EarlierRecord("drive-a", trimmed))
    assert out, "drive A found nothing of that kind"
    return out


def _cells(verdicts: list[ChangeVerdict], which: str) -> set[tuple[int, int]]:
    return {(int(x), int(y)) for v in verdicts for x, y in getattr(v, which)}


def _record_cells(records: list[EarlierRecord]) -> set[tuple[int, int]]:
    return {(int(x), int(y)) for r in records for x, y in r.change.cells}


def _judge(records, prior_xyz, prior_rgb, sources, new_box: bool, new_paint: bool = True):
    prior = PriorPoints.from_layers(
        [{"xyz_city": x, "rgb": c} for x, c in zip(prior_xyz, prior_rgb, strict=True)], sources
    )
    new_xyz, new_rgb = _scene(new_box, new_paint)
    new = merge_layers(list(_tiles(new_xyz, new_rgb).values()))
    return judge_records(records, prior, new, _views([BOX] if new_box else []))


def test_a_new_box_seen_again_is_confirmed_and_gone_again_is_refuted() -> None:
    records = _record(_changes(prior_box=False, new_box=True), KIND_ADDED)
    old, after_a = _scene(False, True), _scene(True, True)  # the map after A: old layer + A's
    layers = ([old[0], after_a[0]], [old[1], after_a[1]], ["old", "drive-a"])
    found = _record_cells(records)
    again = _judge(records, *layers, new_box=True)
    assert len(_cells(again, "confirmed")) >= 0.5 * len(found) and not _cells(again, "refuted")
    gone = _judge(records, *layers, new_box=False)  # a transient: B sees through where it stood
    assert len(_cells(gone, "refuted")) >= 0.5 * len(found) and not _cells(gone, "confirmed")


def test_a_removal_seen_again_is_confirmed_and_the_box_back_refutes_it() -> None:
    records = _record(_changes(prior_box=True, new_box=False), KIND_REMOVED)
    assert all(len(r.change.contradicted_voxels) for r in records)
    after_a = _scene(False, True)  # the box's voxels dropped: the map holds A's look only
    layers = ([after_a[0]], [after_a[1]], ["drive-a"])
    found = _record_cells(records)
    again = _judge(records, *layers, new_box=False)
    assert len(_cells(again, "confirmed")) >= 0.5 * len(found) and not _cells(again, "refuted")
    back = _judge(records, *layers, new_box=True)
    assert len(_cells(back, "refuted")) >= 0.5 * len(found) and not _cells(back, "confirmed")


def test_paint_gone_again_is_confirmed_and_paint_seen_again_refutes_it() -> None:
    records = _record(_changes(False, False, prior_paint=True, new_paint=False), KIND_APPEARANCE)
    after_a = _scene(False, False)  # the old painted ground dropped: A's plain ground
    layers = ([after_a[0]], [after_a[1]], ["drive-a"])
    found = _record_cells(records)
    again = _judge(records, *layers, new_box=False, new_paint=False)
    assert len(_cells(again, "confirmed")) >= 0.5 * len(found) and not _cells(again, "refuted")
    painted = _judge(records, *layers, new_box=False, new_paint=True)
    assert len(_cells(painted, "refuted")) >= 0.5 * len(found) and not _cells(painted, "confirmed")


def test_a_drive_that_did_not_look_says_nothing() -> None:
    records = _record(_changes(prior_box=False, new_box=True), KIND_ADDED)
    xyz, rgb = _scene(True, True)
    prior = PriorPoints.from_layers([{"xyz_city": xyz, "rgb": rgb}], ["drive-a"])
    far = []
    for x in (150.0, 151.0):  # 140 m on: the record's cells are out of reach
        pose = _camera(x)
        z = _raycast(pose, [])
        far.append(view_depth(pose, K, z, np.isfinite(z), width_px=96))
    far_xyz = xyz + np.array([145.0, 0.0, 0.0])
    new = merge_layers(list(_tiles(far_xyz, rgb).values()))
    assert judge_records(records, prior, new, far) == []
    assert judge_records(records, prior, new, []) == []


def test_view_counts_see_through_free_space_and_confirm_surfaces() -> None:
    views = _views([])  # the wall at x = 26 and the ground
    wall_front = np.array([[26.0, 0.0, 2.0]])
    free = np.array([[15.0, 0.0, 2.0]])  # in front of the wall, nothing there
    through, confirmed = view_counts(np.concatenate([wall_front, free]), views, ChangeConfig())
    assert through[1] == len(views) and confirmed[1] == 0
    assert confirmed[0] == len(views) and through[0] == 0


def _drive(name: str, start_ns: int, with_box: bool) -> BuiltTraversal:
    xyz, rgb = _scene(with_box, True)
    meta = TraversalMeta(name, name, CITY, start_time_ns=start_ns, end_time_ns=start_ns + 500)
    return BuiltTraversal(meta, _tiles(xyz, rgb), StageCounts(), tuple(_views([BOX] if with_box else [])))


def _confirmed(maptile: MapTileProcess) -> list[dict]:
    url = f"{maptile.http_base}/v1/changes?city={CITY}&confirmed=true"
    with urllib.request.urlopen(url, timeout=30) as response:
        return json.load(response)


def test_the_writer_commits_the_verdicts_and_the_service_reports_what_is_confirmed(
    maptile: MapTileProcess,
) -> None:
    """Builder -> a real map-tile process: A finds a new box, B sees it again, C finds it gone."""
    old_xyz, old_rgb = _scene(False, True)
    with MapTileClient(maptile.grpc_target) as client:
        client.ingest_traversal(
            TraversalMeta("old", "old", CITY, start_time_ns=1_000, end_time_ns=1_500),
            _tiles(old_xyz, old_rgb),
        )
    writer = LayerWriter(maptile.grpc_target)
    a = writer.write(_drive("drive-a", 2_000, with_box=True))["changes"]
    assert a["area_m2"]["added"] > 0 and a["verdicts"]["records"] == 0  # nothing earlier to judge
    assert _confirmed(maptile) == []  # one drive's finding is not confirmed
    b = writer.write(_drive("drive-b", 3_000, with_box=True))["changes"]
    assert b["verdicts"]["confirmed_cells"] > 0 and b["verdicts"]["refuted_cells"] == 0
    (item,) = _confirmed(maptile)
    assert item["traversal_id"] == "drive-a" and item["kinds"] == ["added"]
    assert (item["confirmed_by"], item["confirmed_time_ns"]) == ("drive-b", 3_000)
    cells = {(round(x / 0.5), round(y / 0.5)) for x, y in item["cells_m"]}
    assert cells and cells <= _box_cells() | _around(_box_cells())
    c = writer.write(_drive("drive-c", 4_000, with_box=False))["changes"]
    assert c["verdicts"]["refuted_cells"] > 0
    assert all(i["traversal_id"] != "drive-a" for i in _confirmed(maptile))  # the latest verdict refutes


def _around(cells: set[tuple[int, int]]) -> set[tuple[int, int]]:
    return {(x + dx, y + dy) for x, y in cells for dx in (-1, 0, 1) for dy in (-1, 0, 1)}


class _TooLargeHere:
    """A map-tile client whose records of one tile outgrow a message."""

    def __init__(self, records: list, too_large: TileKey, implemented: bool = True) -> None:
        self.records, self.too_large, self.asked, self.implemented = records, too_large, [], implemented

    def list_changes(self, city: str, tiles: list[TileKey], before_ns: int = 0) -> list:
        self.asked.append(tuple(tiles))
        if not self.implemented:
            raise ServiceUnavailable("UNIMPLEMENTED", "Method not found!")
        if self.too_large in tiles:
            raise FailedPrecondition("tiles", "their change records take too many bytes; ask for fewer")
        return [d for d in self.records if any(c.tile in tiles for c in d.tiles)]


def test_a_tile_whose_records_are_too_large_is_not_judged_and_the_others_are() -> None:
    found = _changes(prior_box=False, new_box=True)  # A's record: the box added, in one or two tiles
    doc = dataclasses.replace(found, traversal_id="drive-a", observed_time_ns=1_500)
    old, after_a = _scene(False, True), _scene(True, True)
    prior = PriorPoints.from_layers(
        [{"xyz_city": old[0], "rgb": old[1]}, {"xyz_city": after_a[0], "rgb": after_a[1]}], ["old", "drive-a"]
    )
    built = _drive("drive-b", 3_000, with_box=True)
    writer = LayerWriter("unused:0")

    def judged_tiles(client: _TooLargeHere) -> set[TileKey]:
        verdicts = writer._with_verdicts(client, found, prior, built).verdicts  # type: ignore[arg-type]
        return {v.tile for v in verdicts}

    judged = judged_tiles(_TooLargeHere([doc], TileKey("NONE", 0, 0)))
    assert judged == {c.tile for c in doc.tiles}
    blocked = next(iter(judged))
    client = _TooLargeHere([doc], blocked)
    left = judged_tiles(client)
    assert blocked not in left and left == judged - {blocked}
    assert all(len(tiles) == 1 for tiles in client.asked)  # a tile a call
    # a service of a version without ListChanges: the drive's own changes, no verdicts
    older = writer._with_verdicts(_TooLargeHere([doc], blocked, implemented=False), found, prior, built)  # type: ignore[arg-type]
    assert older.verdicts == () and older.tiles == found.tiles
