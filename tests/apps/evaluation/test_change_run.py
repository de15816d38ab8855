"""`priormap eval-changes` end to end: a world with changes ingested through a real map-tile process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from priormap_apps.cli.main import main
from priormap_apps.world.generate import WorldConfig, generate_world
from tests.support.cli import run_priormap
from tests.support.worlds import CHANGED_WORLD

WORLD = CHANGED_WORLD


def test_eval_changes_ingests_in_time_order_and_scores_every_kind(tmp_path: Path) -> None:
    world = tmp_path / "world"
    generate_world(WORLD, world)
    out = tmp_path / "eval"
    argv = ["eval-changes", "--world", str(world), "--backend", "oracle", "--frame-stride", "1"]
    argv += ["--build-cache", str(tmp_path / "builds")]
    done = run_priormap(*argv, "--out", str(out), timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads((out / "changes.json").read_text())
    assert set(figures["kinds"]) == {"barrier", "divider_removed", "building", "parked_row"}
    assert figures["settings"]["logs"] == 4 and figures["tiles"]["expected"] >= 0
    assert "| kind |" in (out / "changes.md").read_text() and (out / "changes.png").stat().st_size > 5_000
    # the flags a later drive confirmed: scored the same way, a part of what was flagged
    confirmed = figures["confirmed"]
    assert set(confirmed["kinds"]) == set(figures["kinds"])
    assert 0 <= confirmed["flagged_area_m2"] <= figures["flagged_area_m2"]
    assert "## Confirmed by a later drive" in (out / "changes.md").read_text()
    assert (out / "changes-confirmed.png").stat().st_size > 5_000
    printed = done.stdout + done.stderr
    assert "log 4/4" in printed
    for part in ("build", "prior read", "compare", "judge", "write"):  # each drive's time, split
        assert f"{part} " in printed.split("log 4/4")[1].splitlines()[0]
    # a second run reads every drive's build from the cache and finds the same changes
    again = run_priormap(*argv, "--out", str(tmp_path / "again"), timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (again.stdout + again.stderr).count("(cached)") == 4 and "(cached)" not in printed
    assert json.loads((tmp_path / "again" / "changes.json").read_text()) == figures


def test_eval_changes_refuses_a_world_without_changes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    world = tmp_path / "plain"
    generate_world(WorldConfig(seed=3, num_logs=2, num_frames=2, width_px=32, lidar=WORLD.lidar), world)
    done = run_priormap(
        "eval-changes", "--world", str(world), "--out", str(tmp_path / "o"), "--backend", "oracle"
    )
    assert done.returncode == 2 and "priormap world --changes" in done.stderr
    argv = ["eval-changes", "--world", str(world), "--out", str(tmp_path / "o")]
    for bad in ("no_such_field=1", "min_through_views=two", "removed_share=0"):  # in this process: faster
        assert main([*argv, "--detector", bad]) == 2
        assert "detector" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    (tmp_path / "a-file").write_text("")
    assert main([*argv, "--build-cache", str(tmp_path / "a-file")]) == 2
    assert "build_cache" in capsys.readouterr().err


def test_eval_changes_compacts_the_map_between_drives(tmp_path: Path) -> None:
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    world = tmp_path / "world"
    generate_world(WORLD, world)
    out = tmp_path / "eval"
    argv = ["eval-changes", "--world", str(world), "--out", str(out), "--backend", "oracle"]
    detector = ["--detector", "min_region_cells=3"]
    done = run_priormap(*argv, "--frame-stride", "2", "--compact-every", "2", *detector, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    printed = done.stdout + done.stderr
    assert "log 2/4" in printed and "tiles compacted" in printed
    figures = json.loads((out / "changes.json").read_text())
    assert figures["settings"]["compact_every"] == 2
    assert figures["settings"]["detector"]["min_region_cells"] == 3
    again = run_priormap(*argv, timeout=120)  # into the same map: it would ingest every drive twice
    assert again.returncode != 0 and "earlier run" in again.stderr
    service = MapTileService(MapStore(str(out / "map.zarr")), cache_bytes=0)
    try:
        traversals = {m.meta.traversal_id for m in service.list_traversals()}
        details = [service.tile_detail(tile) for tile in {c.tile for c in service.compactions()}]
    finally:
        service.close()
    # the last compaction followed the fourth log: each tile's merged layer stands for every drive over it
    assert len(traversals) == 4 and details
    for detail in details:
        assert detail.merged is not None and not detail.merged.uncovered
        assert {r.traversal_id for r in detail.merged.covered} == {r.traversal_id for r in detail.layers}
    assert {r.traversal_id for d in details for r in d.layers} == traversals
    bad = run_priormap(*argv, "--compact-every", "-1")
    assert bad.returncode == 2 and "compact_every" in bad.stderr
