"""The wire form of map changes: what the SDK sends is what the service reads back, and malformed bytes
are refused naming the part at fault."""

from __future__ import annotations

import numpy as np
import pytest

from priormap import wire_changes
from priormap.changes import KIND_ADDED, KIND_REMOVED, TileChange, TraversalChanges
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
