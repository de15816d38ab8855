"""`priormap bench maptile` end to end on a tiny map: every measurement runs against real service
processes, the patches over the wire equal the in-process one, and every goal gets a verdict."""

from __future__ import annotations

import json
from pathlib import Path

from priormap_apps.bench.maptile_latency import timed_pair
from priormap_apps.cli.main import main


def test_a_timed_pair_alternates_which_call_goes_first() -> None:
    calls: list[str] = []
    for i in range(4):
        a, b = timed_pair(i, lambda: calls.append("a"), lambda: calls.append("b"))
        assert a >= 0 and b >= 0
    assert calls == ["a", "b", "b", "a", "a", "b", "b", "a"]


def test_a_tiny_run_reports_every_measurement_and_goal(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "maptile", "--workdir", str(tmp_path / "work"), "--extent-m", "100", "--traversals", "2"]
    argv += ["--points", "1500", "--queries", "3", "--throughput-s", "1", "--wire-repeats", "1"]
    assert main([*argv, "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("inprocess_cold", "inprocess_warm", "grpc_warm", "tile_cache_patch_warm"):
        assert result[key]["n"] == 3 and result[key]["p50_ms"] > 0
    # the tile cache is timed beside the in-process read, and its ratio is that of the two medians
    alongside = result["tile_cache_inprocess_alongside"]["p50_ms"]
    assert result["tile_cache_x_inprocess"] == result["tile_cache_patch_warm"]["p50_ms"] / alongside
    # and the warm read beside a memcpy of its own bytes
    warm = result["inprocess_warm"]
    assert warm["memcpy_alongside"]["n"] == 3
    assert warm["x_memcpy"] == warm["p50_ms"] / warm["memcpy_alongside"]["p50_ms"]
    assert set(result["goals"]) >= {"warm_within_2x_memcpy", "tile_cache_within_1.1x_inprocess"}
    assert all(isinstance(v, bool) for v in result["goals"].values())
    assert result["wire"]["equal_to_inprocess"] == {"grpc": True, "flight": True}
