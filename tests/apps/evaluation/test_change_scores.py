"""Scoring of change detection: detectability, area recall and precision, latency, tiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from priormap.changes import KIND_ADDED, KIND_REMOVED, TileChange, TraversalChanges
from priormap.mapformat import TileKey
from priormap_apps.evaluation.changes import ChangeTruth, detectable, plot_changes, score_changes

HOUR = 3_600_000_000_000
TIMES = {"a": 1 * HOUR, "b": 5 * HOUR, "c": 9 * HOUR}


def _truth(
    change_id: str, kind: str, x0: float, x1: float, changed: set[str], original: set[str]
) -> ChangeTruth:
    region = np.array([[x0, 0.0], [x1, 0.0], [x1, 2.0], [x0, 2.0]])
    return ChangeTruth(change_id, kind, region, frozenset(changed), frozenset(original))


def _doc(log: str, cells: list[tuple[int, int]], kind: int) -> TraversalChanges:
    change = TileChange(TileKey("SYN", 0, 0), np.array(cells), np.full(len(cells), kind), observed_cells=400)
    return TraversalChanges(log, "SYN", TIMES[log], (change,))


def _cells(x0: float, x1: float) -> list[tuple[int, int]]:
    return [(i, j) for i in range(int(x0 * 2), int(x1 * 2)) for j in range(4)]


def test_a_change_is_detectable_only_after_a_log_in_the_other_state() -> None:
    truth = _truth("b1", "barrier", 10, 20, changed={"b", "c"}, original={"a"})
    assert detectable(truth, ["c", "b", "a"], TIMES).log_id == "b"
    assert detectable(truth, ["b", "c"], TIMES).log_id is None  # the map never held the old state


def test_found_area_right_kind_and_latency() -> None:
    barrier = _truth("b1", "barrier", 10, 20, changed={"b", "c"}, original={"a"})
    divider = _truth("d1", "divider_removed", 30, 40, changed={"c"}, original={"a", "b"})
    docs = [_doc("c", [*_cells(10, 20), (90, 90)], KIND_ADDED)]  # found one log late, plus a false cell
    near = {"b1": ["a", "b", "c"], "d1": ["a", "b", "c"]}
    figures = score_changes([barrier, divider], docs, near, TIMES)
    b = figures["kinds"]["barrier"]
    assert (b["detectable"], b["flagged"], b["area_recall"], b["area_recall_right_kind"]) == (1, 1, 1.0, 1.0)
    assert b["median_latency_logs"] == 1.0 and b["median_latency_h"] == 4.0
    d = figures["kinds"]["divider_removed"]
    assert (d["detectable"], d["flagged"], d["area_recall"]) == (1, 0, 0.0)
    assert figures["false_area_m2"] == 0.25 and 0.97 < figures["area_precision"] < 1.0
    assert figures["false_area_by_kind_m2"] == {"removed": 0.0, "added": 0.25, "appearance": 0.0}
    assert figures["tiles"] == {"flagged": 1, "expected": 1, "precision": 1.0, "recall": 1.0}


def test_the_wrong_kind_counts_as_found_but_not_right(tmp_path: Path) -> None:
    barrier = _truth("b1", "barrier", 10, 20, changed={"b"}, original={"a"})
    docs = [_doc("b", _cells(10, 20), KIND_REMOVED)]
    figures = score_changes([barrier], docs, {"b1": ["a", "b"]}, TIMES)
    k = figures["kinds"]["barrier"]
    assert (k["area_recall"], k["area_recall_right_kind"], k["median_latency_logs"]) == (1.0, 0.0, 0.0)
    plot_changes([barrier], docs, tmp_path / "changes.png")
    assert (tmp_path / "changes.png").stat().st_size > 5_000


def test_a_parked_row_is_not_expected_in_the_map() -> None:
    row = _truth("p1", "parked_row", 10, 20, changed={"b"}, original={"a"})
    figures = score_changes([row], [], {"p1": ["a", "b"]}, TIMES)
    assert figures["kinds"]["parked_row"]["detectable"] == 0
    assert figures["tiles"]["expected"] == 0 and figures["changes"][0]["flagged_area_m2"] == 0.0
