"""Verdicts of later drives on earlier change records, and the confirmed part of a change they leave."""

from __future__ import annotations

import numpy as np
import pytest

from priormap.changes import (
    KIND_ADDED,
    KIND_REMOVED,
    ChangeVerdict,
    TileChange,
    TraversalChanges,
    confirmed_cells,
    confirmed_changes,
)
from priormap.errors import InvalidArgument
from priormap.mapformat import TileKey

TILE = TileKey("SYN", 0, 0)
# cell (1, 1) removed, with two contradicted voxels in it; cell (40, 40) added
EARLY = TraversalChanges(
    "early",
    "SYN",
    100,
    (
        TileChange(
            TILE,
            np.array([[1, 1], [40, 40]]),
            [KIND_REMOVED, KIND_ADDED],
            np.array([[3, 3, 0], [4, 4, 1], [50, 50, 0]]),  # the last one in cell (20, 20): not a cell
            observed_cells=100,
        ),
    ),
)


def _judge(name: str, time_ns: int, confirmed: list[list[int]], refuted: list[list[int]]) -> TraversalChanges:
    yes, no = np.array(confirmed).reshape(-1, 2), np.array(refuted).reshape(-1, 2)
    verdict = ChangeVerdict("early", TILE, yes, no)
    return TraversalChanges(name, "SYN", time_ns, (), (verdict,))


def test_a_change_counts_where_a_later_drive_confirmed_it() -> None:
    assert confirmed_changes([EARLY]) == []  # one drive alone confirms nothing
    docs = [EARLY, _judge("second", 200, [[1, 1]], [])]
    (found,) = confirmed_changes(docs)
    part = found.change
    assert found.doc.traversal_id == "early"
    assert (found.confirmation.time_ns, found.confirmation.traversal_id) == (200, "second")
    assert part.cells.tolist() == [[1, 1]] and part.kinds.tolist() == [KIND_REMOVED]
    assert part.contradicted_voxels.tolist() == [[3, 3, 0], [4, 4, 1]]  # only the confirmed cell's voxels
    assert part.observed_cells == 100 and part.score == pytest.approx(0.01)
    assert confirmed_changes(docs, min_score=0.02) == []
    assert confirmed_changes(docs, since_ns=201) == []  # `since` counts from the confirmation
    assert len(confirmed_changes(docs, since_ns=200)) == 1


def test_the_latest_verdict_on_a_cell_wins_and_a_confirmation_keeps_its_first_time() -> None:
    confirm, refute = _judge("second", 200, [[1, 1], [40, 40]], []), _judge("third", 300, [], [[40, 40]])
    cells = confirmed_cells([refute, EARLY, confirm])  # in any order given: by observed time
    assert cells[("early", TILE)].cells.size == 1
    (found,) = confirmed_changes([EARLY, confirm, refute])
    assert found.change.cells.tolist() == [[1, 1]] and found.confirmation.time_ns == 200
    again = _judge("fourth", 400, [[40, 40], [1, 1]], [])
    (found,) = confirmed_changes([EARLY, confirm, refute, again])
    assert sorted(found.change.cells.tolist()) == [[1, 1], [40, 40]]
    assert found.confirmation.time_ns == 200  # (1, 1) stayed confirmed since the second drive
    gone = _judge("fifth", 500, [], [[1, 1], [40, 40]])
    assert confirmed_changes([EARLY, confirm, refute, again, gone]) == []


def test_verdicts_survive_the_stored_form_and_old_documents_have_none() -> None:
    doc = _judge("second", 200, [[1, 1]], [[40, 40]])
    back = TraversalChanges.from_json(doc.to_json())
    assert back.to_json() == doc.to_json()
    (verdict,) = back.verdicts
    assert verdict.confirmed.tolist() == [[1, 1]] and verdict.refuted.tolist() == [[40, 40]]
    old = EARLY.to_json()
    del old["verdicts"]
    assert TraversalChanges.from_json(old).verdicts == ()


@pytest.mark.parametrize(
    ("confirmed", "refuted", "field"),
    [
        ([[100, 0]], [], "confirmed"),  # outside the tile
        ([], [[1, 1], [1, 1]], "refuted"),  # repeated
        ([[1, 1]], [[1, 1]], "refuted"),  # both
    ],
)
def test_malformed_verdicts_are_refused_by_name(
    confirmed: list[list[int]], refuted: list[list[int]], field: str
) -> None:
    with pytest.raises(InvalidArgument) as refused:
        ChangeVerdict("early", TILE, np.array(confirmed).reshape(-1, 2), np.array(refuted).reshape(-1, 2))
    assert refused.value.field == field


def test_a_drive_judges_only_others_once_each_in_its_city() -> None:
    verdict = ChangeVerdict("early", TILE, np.array([[1, 1]]), np.zeros((0, 2)))
    with pytest.raises(InvalidArgument, match="own"):
        TraversalChanges("early", "SYN", 200, (), (verdict,))
    with pytest.raises(InvalidArgument, match="two verdicts"):
        TraversalChanges("second", "SYN", 200, (), (verdict, verdict))
    elsewhere = ChangeVerdict("early", TileKey("OTH", 0, 0), np.array([[1, 1]]), np.zeros((0, 2)))
    with pytest.raises(InvalidArgument, match="city"):
        TraversalChanges("second", "SYN", 200, (), (elsewhere,))
