"""Map changes in the map-tile service, in process over real zarr stores: a commit stores them (before
its manifest, bound to it), the catalog indexes them (also on a replica's refresh), retrieval and the
differential fetch leave out the points a later drive contradicted, and delete takes them away."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from priormap.changes import KIND_REMOVED, ChangeVerdict, TileChange, TraversalChanges, cells_of
from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.retrieval import PatchQuery
from priormap_maptile.service import MapTileService, TileEvent
from priormap_maptile.store import MapStore
from tests.services.maptile.change_scene import (
    CITY,
    T0_POINTS,
    T1_POINTS,
    D,
    P,
    Q,
    R,
    T,
    U,
    has_point,
    layers,
    meta,
    trav1_changes,
)
from tests.services.maptile.conftest import ingest

CENTRE = SE3.from_yaw(0.0, np.array([50.0, 25.0, 0.0]))


def commit(service: MapTileService, i: int, points: dict, changes: object = None):  # type: ignore[no-untyped-def]
    """Write and commit trav-i with these changes."""
    session = service.begin_traversal(meta(i))
    ids = [service.put_layer(session, tile, lp).layer_id for tile, lp in layers(points).items()]
    return service.commit_traversal(session, ids, changes)  # type: ignore[arg-type]


@pytest.fixture
def events(service: MapTileService) -> list[TileEvent]:
    found: list[TileEvent] = []
    service.add_listener(found.append)
    return found


@pytest.fixture
def changed(service: MapTileService, events: list[TileEvent]) -> MapTileService:
    """The scene: trav-0, then trav-1 with its changes."""
    commit(service, 0, T0_POINTS)
    commit(service, 1, T1_POINTS, trav1_changes())
    return service


def _query(service: MapTileService, **extra: object) -> PatchQuery:
    return service.make_query(city=CITY, city_T_ego=CENTRE, range_m=50.0, **extra)


def test_a_commit_stores_its_changes_and_lists_them(
    changed: MapTileService, events: list[TileEvent], store_path: Path
) -> None:
    start = meta(1).start_time_ns
    listed = changed.changes(CITY, since_ns=start)
    assert [(doc.traversal_id, c.tile) for doc, c in listed] == [("trav-1", T), ("trav-1", U)]
    assert changed.changes(CITY, since_ns=start + 1) == []
    assert [c.tile for _, c in changed.changes(CITY, min_score=0.01)] == [U]
    coverage = {r.key: r for r in changed.coverage(CITY)}
    assert coverage[T].change_score == pytest.approx(1 / 400) and coverage[T].last_changed_ns == start
    assert coverage[U].change_score == pytest.approx(4 / 100)
    stored = json.loads((store_path / "changes" / "trav-1.json").read_text())
    assert stored["manifest_version"] == changed.get_traversal("trav-1").version
    commit_event = events[-1]
    assert commit_event.changes is not None and commit_event.changes.traversal_id == "trav-1"
    assert set(commit_event.tiles) == {T, U}  # U has no layer of trav-1: its contradiction moved it
    with pytest.raises(InvalidArgument, match="min_score"):
        changed.changes(CITY, min_score=1.5)


def test_contradicted_points_are_left_out_unless_kept(changed: MapTileService) -> None:
    default = changed.get_patch(_query(changed, columns=("xyz_ego", "first_seen_ns")))
    xyz = default.columns["xyz_ego"] + CENTRE.translation.astype(np.float32)  # the pose has no rotation
    assert not has_point(xyz, P) and not has_point(xyz, R) and has_point(xyz, Q)
    assert default.point_count == 5 - 2 + 2
    rows = [(pl.row_offset, pl.point_count) for pl in default.layers]
    assert rows == [(0, 2), (2, 2), (4, 1)]  # T: trav-0 less P, trav-1; U: trav-0 less R; no gaps
    seen = default.columns["first_seen_ns"]
    assert seen.tolist() == [meta(0).start_time_ns] * 2 + [meta(1).start_time_ns] * 2 + [
        meta(0).start_time_ns
    ]
    assert sum(pl.layer.point_count for pl in default.layers) == default.point_count
    kept = changed.get_patch(_query(changed, keep_contradicted=True))
    kept_xyz = kept.columns["xyz_ego"] + CENTRE.translation.astype(np.float32)
    assert kept.point_count == 7 and has_point(kept_xyz, P) and has_point(kept_xyz, R)
    plan = changed.plan_patch(_query(changed))  # what the streaming transports send
    assert plan.point_count == default.point_count
    streamed = np.concatenate([cols["xyz_ego"] for _, cols in plan.iter_layers()])
    assert np.array_equal(streamed, default.columns["xyz_ego"])


@pytest.mark.parametrize(
    "excluding", [{"exclude_traversal_ids": frozenset({"trav-1"})}, {"current_log_id": "log-1"}]
)
def test_a_query_that_excludes_the_contradicting_drive_does_not_see_its_evidence(
    changed: MapTileService, excluding: dict[str, object]
) -> None:
    patch = changed.get_patch(_query(changed, **excluding))  # a replay of trav-1 itself
    xyz = patch.columns["xyz_ego"] + CENTRE.translation.astype(np.float32)
    assert has_point(xyz, P) and has_point(xyz, R) and not has_point(xyz, Q)
    assert patch.excluded_traversal_ids == ("trav-1",)


def test_the_differential_fetch_never_sends_a_contradicted_point(service: MapTileService) -> None:
    commit(service, 0, T0_POINTS)
    before = service.get_tiles(CITY, CENTRE, 50.0, {})
    held = {t.key: t.version for t in before.tiles}
    commit(service, 1, T1_POINTS, trav1_changes())
    after = service.get_tiles(CITY, CENTRE, 50.0, held)
    assert {t.key for t in after.tiles} == {T, U}  # U moved although trav-1 has no layer there
    for tile in after.tiles:
        for record, cols in tile.layers:
            assert record.point_count == len(cols["xyz_city"]) == len(cols["descriptor"])
            assert not has_point(cols["xyz_city"], P) and not has_point(cols["xyz_city"], R)
    t_layers = next(t for t in after.tiles if t.key == T).layers
    assert any(has_point(cols["xyz_city"], Q) for _, cols in t_layers)
    assert all([r.traversal_id for r in t.contradicted_by] == ["trav-1"] for t in after.tiles)
    again = service.get_tiles(CITY, CENTRE, 50.0, {t.key: t.version for t in after.tiles})
    assert again.tiles == () and set(again.unchanged) == {T, U}


def test_a_later_drive_that_sees_the_surface_again_brings_it_back(changed: MapTileService) -> None:
    commit(changed, 2, {T: [P]})  # trav-2 sees P's surface again: its own point is served
    xyz = changed.get_patch(_query(changed)).columns["xyz_ego"] + CENTRE.translation.astype(np.float32)
    assert np.count_nonzero(np.all(np.abs(xyz - np.float32(P)) < 1e-4, axis=1)) == 1


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        (lambda: trav1_changes(dataclasses.replace(meta(1), traversal_id="trav-9")), "changes.traversal_id"),
        (lambda: trav1_changes(dataclasses.replace(meta(1), start_time_ns=5)), "changes.observed_time_ns"),
        (lambda: [object()], "changes"),
    ],
)
def test_foreign_changes_are_refused_and_commit_nothing(
    service: MapTileService, store_path: Path, changes, field
) -> None:
    session = service.begin_traversal(meta(1))
    ids = [service.put_layer(session, t, lp).layer_id for t, lp in layers(T1_POINTS).items()]
    with pytest.raises(InvalidArgument) as refused:
        service.commit_traversal(session, ids, changes())
    assert refused.value.field == field
    assert service.list_traversals() == [] and not (store_path / "changes").exists()
    service.commit_traversal(session, ids)  # the session is still open: the writer may fix and retry
    assert service.traversal_changes("trav-1") is None


def test_changes_of_another_city_are_refused_when_built() -> None:
    with pytest.raises(InvalidArgument, match="not in city"):
        TraversalChanges("trav-1", "PIT", 0, trav1_changes().tiles)
    with pytest.raises(InvalidArgument, match="outside tile"):
        TileChange(T, np.array([[100, 0]]), [1], observed_cells=10)


def test_delete_takes_the_changes_away(changed: MapTileService, store_path: Path) -> None:
    version = changed.tile_version(U)
    changed.delete_traversal("trav-1")
    assert not (store_path / "changes" / "trav-1.json").exists()
    assert changed.changes(CITY) == [] and changed.tile_version(U) != version
    assert all(r.change_score == 0 and r.last_changed_ns == 0 for r in changed.coverage(CITY))
    assert changed.get_patch(_query(changed)).point_count == 5


def test_a_re_ingest_without_changes_drops_them(changed: MapTileService, store_path: Path) -> None:
    commit(changed, 1, T1_POINTS)
    assert changed.changes(CITY) == [] and not (store_path / "changes" / "trav-1.json").exists()
    assert changed.get_patch(_query(changed)).point_count == 7


def test_a_second_instance_sees_the_changes_on_refresh(store_path: Path) -> None:
    writer = MapTileService(MapStore(str(store_path), descriptor_dim=D))
    reader = MapTileService(MapStore(str(store_path), create=False))
    try:
        commit(writer, 0, T0_POINTS)
        reader.refresh()
        assert reader.get_patch(_query(reader)).point_count == 5
        commit(writer, 1, T1_POINTS, trav1_changes())
        assert set(reader.refresh()) == {T, U}
        assert [c.tile for _, c in reader.changes(CITY)] == [T, U]
        assert reader.get_patch(_query(reader)).point_count == 5 - 2 + 2
        assert {r.key: r.version for r in reader.coverage(CITY)} == {
            r.key: r.version for r in writer.coverage(CITY)
        }
        writer.delete_traversal("trav-1")
        reader.refresh()
        assert reader.changes(CITY) == []
    finally:
        writer.close()
        reader.close()


def test_an_orphan_changes_document_is_ignored_and_collected(store_path: Path) -> None:
    writer = MapTileService(MapStore(str(store_path), descriptor_dim=D))
    try:
        ingest(writer, meta(0), layers(T0_POINTS))
        # A crash after the changes were written but before the manifest: of a new traversal, and of a
        # re-ingest of trav-0 (the document names a version no manifest has).
        writer.store.put_changes(trav1_changes(), "never-committed")
        writer.store.put_changes(trav1_changes(meta(0)), "never-committed")
        fresh = MapTileService(MapStore(str(store_path), create=False))
        try:
            assert fresh.changes(CITY) == [] and fresh.get_patch(_query(fresh)).point_count == 5
        finally:
            fresh.close()
        writer.refresh()
        assert writer.changes(CITY) == []
        assert writer.store.list_changes() == ["trav-0", "trav-1"]
        writer.garbage_collect(grace_s=3600)
        assert writer.store.list_changes() == ["trav-0", "trav-1"]  # young: maybe a commit in flight
        writer.garbage_collect(grace_s=0)
        assert writer.store.list_changes() == []
    finally:
        writer.close()


def test_garbage_collection_keeps_committed_changes(changed: MapTileService) -> None:
    changed.garbage_collect(grace_s=0)
    assert changed.store.list_changes() == ["trav-1"] and len(changed.changes(CITY)) == 2


def test_a_merged_tile_contradicted_later_is_read_from_its_traversal_layers(service: MapTileService) -> None:
    commit(service, 0, T0_POINTS)
    service.compact(CITY)
    merged = service.get_patch(_query(service))
    assert all(pl.layer.is_merged for pl in merged.layers) and merged.point_count == 5
    commit(service, 1, T1_POINTS, trav1_changes())
    default = service.get_patch(_query(service))
    assert not any(pl.layer.is_merged for pl in default.layers)  # the merged layer holds P and R
    assert default.point_count == 5 - 2 + 2
    kept = service.get_patch(_query(service, keep_contradicted=True))
    assert [pl.layer.is_merged for pl in kept.layers] == [True, False, True]  # T: merged, trav-1; U
    service.compact(CITY)  # a compaction that covers trav-1 still holds P's voxel: still unread
    assert not any(pl.layer.is_merged for pl in service.get_patch(_query(service)).layers)
    tiles = service.get_tiles(CITY, CENTRE, 50.0, {}, merged=True)
    assert all(t.voxel_m == 0 for t in tiles.tiles)
    assert not any(has_point(c["xyz_city"], P) for t in tiles.tiles for _, c in t.layers)


def test_a_merged_tile_of_later_drives_only_stays_merged(service: MapTileService) -> None:
    commit(service, 1, T1_POINTS, trav1_changes())  # contradicts nothing older than itself
    service.compact(CITY)
    patch = service.get_patch(_query(service))
    assert patch.layers and all(pl.layer.is_merged for pl in patch.layers)


def _verdict_of_trav2(confirmed: np.ndarray, refuted: np.ndarray) -> TraversalChanges:
    return TraversalChanges(
        "trav-2", CITY, meta(2).start_time_ns, (), (ChangeVerdict("trav-1", U, confirmed, refuted),)
    )


def test_a_later_drive_confirms_part_of_a_change(changed: MapTileService, store_path: Path) -> None:
    assert changed.confirmed_changes(CITY) == []  # one drive's flags are not confirmed
    r_cell, paint = cells_of(np.array([R])), np.array([[140, 60], [141, 60], [142, 61]])
    commit(changed, 2, {T: [(45.0, 45.0, 0.1)]}, _verdict_of_trav2(r_cell, paint[:1]))
    assert [(d.traversal_id, c.tile) for d, c in changed.changes(CITY)] == [("trav-1", T), ("trav-1", U)]
    (found,) = changed.confirmed_changes(CITY)
    part = found.change
    assert found.doc.traversal_id == "trav-1" and part.tile == U
    assert (found.confirmation.traversal_id, found.confirmation.time_ns) == ("trav-2", meta(2).start_time_ns)
    assert part.cells.tolist() == r_cell.tolist() and part.kinds.tolist() == [KIND_REMOVED]
    assert len(part.contradicted_voxels) == 1 and part.score == pytest.approx(0.01)
    stored = json.loads((store_path / "changes" / "trav-2.json").read_text())
    assert stored["tiles"] == [] and stored["verdicts"][0]["traversal_id"] == "trav-1"
    # the records a fourth drive would judge: those with a change in its tiles, observed before it
    assert [d.traversal_id for d in changed.change_records(CITY, [U], meta(3).start_time_ns)] == ["trav-1"]
    assert changed.change_records(CITY, [U], meta(1).start_time_ns) == []
    assert changed.change_records(CITY, [TileKey(CITY, 9, 9)]) == []
    with pytest.raises(InvalidArgument, match="city"):
        changed.change_records(CITY, [TileKey("OTH", 0, 0)])
    with pytest.raises(InvalidArgument, match="before_ns"):
        changed.change_records(CITY, [U], -1)
