"""The wire form of map changes: what the SDK sends is what the service reads back, and malformed bytes
are refused naming the part at fault."""

from __future__ import annotations

import numpy as np
import pytest

from priormap import wire_changes
from priormap.changes import KIND_ADDED, KIND_REMOVED, ChangeVerdict, TileChange, TraversalChanges
from priormap.errors import InvalidArgument
from priormap.mapformat import TileKey
from priormap.v1 import maptile_pb2

TILE = TileKey("SYN", -1, 2)
CHANGE = TileChange(
    TILE,
    np.array([[-100, 200], [-1, 299]]),
    [KIND_REMOVED, KIND_ADDED | KIND_REMOVED],
    np.array([[-250, 500, -3], [-1, 749, 40]]),
    observed_cells=50,
)
DOC = TraversalChanges("trav-1", "SYN", 123, (CHANGE,))


def test_a_commit_request_carries_the_changes_unchanged() -> None:
    request = wire_changes.changes_to_request(maptile_pb2.CommitTraversalRequest(), DOC)
    back = wire_changes.changes_from_request(
        maptile_pb2.CommitTraversalRequest.FromString(request.SerializeToString())
    )
    assert isinstance(back, TraversalChanges) and back.to_json() == DOC.to_json()
    request.ClearField("changes_traversal_id")  # bare tile changes: the session's
    bare = wire_changes.changes_from_request(request)
    assert isinstance(bare, tuple) and bare[0].to_json() == CHANGE.to_json()
    assert wire_changes.changes_from_request(maptile_pb2.CommitTraversalRequest()) is None


def _message(**edit: object) -> maptile_pb2.TileChange:
    message = wire_changes.tile_change_to_proto(CHANGE)
    for name, value in edit.items():
        setattr(message, name, value)
    return message


@pytest.mark.parametrize(
    ("message", "field"),
    [
        (_message(cells=b"\x00" * 7), "tile_changes[0].cells"),
        (_message(kinds=b"\x01"), "tile_changes[0].kinds"),
        (_message(kinds=b"\x01\x08"), "tile_changes[0].kinds"),
        (_message(contradicted_voxels=b"\x00" * 8), "tile_changes[0].contradicted_voxels"),
        (_message(cells=np.array([[0, 0], [1, 1]], "<i4").tobytes()), "tile_changes[0].cells"),
        (_message(observed_cells=-1), "tile_changes[0].observed_cells"),
        (maptile_pb2.TileChange(), "tile_changes[0].tile"),
    ],
)
def test_malformed_tile_changes_are_refused_by_name(message: maptile_pb2.TileChange, field: str) -> None:
    with pytest.raises(InvalidArgument) as refused:
        wire_changes.tile_changes_from_proto([message])
    assert refused.value.field == field


def test_two_changes_of_one_tile_are_refused() -> None:
    request = wire_changes.changes_to_request(maptile_pb2.CommitTraversalRequest(), DOC)
    request.tile_changes.append(request.tile_changes[0])
    with pytest.raises(InvalidArgument, match="two changes"):
        wire_changes.changes_from_request(request)


VERDICT = ChangeVerdict("trav-0", TILE, np.array([[-100, 200]]), np.array([[-1, 299]]))


def test_a_commit_request_carries_verdicts_with_or_without_changes_of_its_own() -> None:
    for tiles in ((CHANGE,), ()):
        doc = TraversalChanges("trav-1", "SYN", 123, tiles, (VERDICT,))
        request = wire_changes.changes_to_request(maptile_pb2.CommitTraversalRequest(), doc)
        back = wire_changes.changes_from_request(
            maptile_pb2.CommitTraversalRequest.FromString(request.SerializeToString())
        )
        assert isinstance(back, TraversalChanges) and back.to_json() == doc.to_json()
    request.ClearField("changes_traversal_id")  # a verdict must say whose it is
    with pytest.raises(InvalidArgument) as refused:
        wire_changes.changes_from_request(request)
    assert refused.value.field == "changes_traversal_id"


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        ({"confirmed_cells": b"\x00" * 6}, "verdicts[0].confirmed_cells"),
        ({"refuted_cells": np.array([[0, 0]], "<i4").tobytes()}, "verdicts[0].refuted"),
        ({"traversal_id": "../x"}, "verdicts[0].traversal_id"),
        ({"traversal_id": "trav-1"}, "tile_changes.verdicts"),  # its own changes
    ],
)
def test_malformed_verdicts_are_refused_by_name(edit: dict[str, object], field: str) -> None:
    request = wire_changes.changes_to_request(
        maptile_pb2.CommitTraversalRequest(), TraversalChanges("trav-1", "SYN", 123, (), (VERDICT,))
    )
    for name, value in edit.items():
        setattr(request.verdicts[0], name, value)
    with pytest.raises(InvalidArgument) as refused:
        wire_changes.changes_from_request(request)
    assert refused.value.field == field


def test_a_change_record_lists_only_the_asked_tiles() -> None:
    other = TileChange(TileKey("SYN", 5, 5), np.array([[500, 500]]), [KIND_ADDED], observed_cells=1)
    doc = TraversalChanges("trav-1", "SYN", 123, (CHANGE, other))
    message = wire_changes.record_to_proto(doc, [TILE])
    wired = maptile_pb2.ChangeRecord.FromString(message.SerializeToString())
    back = wire_changes.record_from_proto(wired, "r")
    assert back.traversal_id == "trav-1" and back.observed_time_ns == 123
    assert [c.to_json() for c in back.tiles] == [CHANGE.to_json()]
    with pytest.raises(InvalidArgument) as refused:
        wire_changes.record_from_proto(maptile_pb2.ChangeRecord(traversal_id="trav-1"), "records[0]")
    assert refused.value.field == "records[0].tile_changes"
