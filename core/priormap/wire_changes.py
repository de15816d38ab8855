"""Codecs between map changes (`priormap.changes`) and their wire form (`TileChange` of maptile.proto).

A tile change travels as raw little-endian int32 arrays (cells as (x, y) pairs, contradicted voxels
as (x, y, z) triples) and one uint8 kind mask per cell. Every malformed part is refused with an
InvalidArgument that names it (`tile_changes[i].cells`, ...), before anything is stored.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from priormap.changes import ChangeVerdict, TileChange, TraversalChanges
from priormap.errors import InvalidArgument
from priormap.mapformat import TileKey, validate_city, validate_id
from priormap.typing import NDArrayI64
from priormap.v1 import common_pb2, maptile_pb2


def _int32_rows(data: bytes, width: int, field: str) -> NDArrayI64:
    """Little-endian int32 rows of `width` values, as int64."""
    if len(data) % (4 * width):
        raise InvalidArgument(field, f"{len(data)} bytes is not a whole number of {width}-int32 rows")
    return np.frombuffer(data, dtype="<i4").reshape(-1, width).astype(np.int64)


def _int32_bytes(values: np.ndarray, field: str) -> bytes:
    """Values as little-endian int32 bytes (refused when one does not fit)."""
    v = np.asarray(values, dtype=np.int64)
    if v.size and (v.min() < np.iinfo(np.int32).min or v.max() > np.iinfo(np.int32).max):
        raise InvalidArgument(field, "a value does not fit in int32")
    return v.astype("<i4").tobytes()


def tile_change_to_proto(change: TileChange) -> maptile_pb2.TileChange:
    """The wire form of one tile change."""
    t = change.tile
    return maptile_pb2.TileChange(
        tile=common_pb2.TileKey(city=t.city, tx=t.tx, ty=t.ty),
        cells=_int32_bytes(change.cells, "cells"),
        kinds=change.kinds.astype(np.uint8).tobytes(),
        contradicted_voxels=_int32_bytes(change.contradicted_voxels, "contradicted_voxels"),
        observed_cells=change.observed_cells,
    )


def tile_change_from_proto(message: maptile_pb2.TileChange, field: str = "tile_change") -> TileChange:
    """One validated tile change; errors name `field` and the part at fault."""
    if not message.HasField("tile"):
        raise InvalidArgument(f"{field}.tile", "is required")
    city = validate_city(message.tile.city, f"{field}.tile.city")
    cells = _int32_rows(message.cells, 2, f"{field}.cells")
    kinds = np.frombuffer(message.kinds, dtype=np.uint8)
    if len(kinds) != len(cells):
        raise InvalidArgument(f"{field}.kinds", f"{len(kinds)} kind bytes for {len(cells)} cells")
    voxels = _int32_rows(message.contradicted_voxels, 3, f"{field}.contradicted_voxels")
    try:
        return TileChange(
            tile=TileKey(city, int(message.tile.tx), int(message.tile.ty)),
            cells=cells,
            kinds=kinds,
            contradicted_voxels=voxels,
            observed_cells=int(message.observed_cells),
        )
    except InvalidArgument as exc:
        raise InvalidArgument(f"{field}.{exc.field}", exc.message) from exc


def tile_changes_to_proto(changes: TraversalChanges) -> list[maptile_pb2.TileChange]:
    """The `tile_changes` of a commit request."""
    return [tile_change_to_proto(c) for c in changes.tiles]


def tile_changes_from_proto(messages: Iterable[maptile_pb2.TileChange]) -> tuple[TileChange, ...]:
    """The validated tile changes of a commit request (`tile_changes[i]` names a refused one)."""
    return tuple(tile_change_from_proto(m, f"tile_changes[{i}]") for i, m in enumerate(messages))


def verdict_to_proto(verdict: ChangeVerdict) -> maptile_pb2.ChangeVerdict:
    """The wire form of one verdict."""
    t = verdict.tile
    return maptile_pb2.ChangeVerdict(
        traversal_id=verdict.traversal_id,
        tile=common_pb2.TileKey(city=t.city, tx=t.tx, ty=t.ty),
        confirmed_cells=_int32_bytes(verdict.confirmed, "confirmed_cells"),
        refuted_cells=_int32_bytes(verdict.refuted, "refuted_cells"),
    )


def verdict_from_proto(message: maptile_pb2.ChangeVerdict, field: str) -> ChangeVerdict:
    """One validated verdict; errors name `field` and the part at fault."""
    if not message.HasField("tile"):
        raise InvalidArgument(f"{field}.tile", "is required")
    city = validate_city(message.tile.city, f"{field}.tile.city")
    try:
        return ChangeVerdict(
            traversal_id=validate_id(message.traversal_id, f"{field}.traversal_id"),
            tile=TileKey(city, int(message.tile.tx), int(message.tile.ty)),
            confirmed=_int32_rows(message.confirmed_cells, 2, f"{field}.confirmed_cells"),
            refuted=_int32_rows(message.refuted_cells, 2, f"{field}.refuted_cells"),
        )
    except InvalidArgument as exc:
        name = exc.field if exc.field.startswith(field) else f"{field}.{exc.field}"
        raise InvalidArgument(name, exc.message) from exc


def changes_from_request(
    request: maptile_pb2.CommitTraversalRequest,
) -> TraversalChanges | tuple[TileChange, ...] | None:
    """What a commit request says of changes, validated (None: it carries none).

    A request that names the traversal the changes were computed for (`changes_traversal_id`) gives
    the whole document, tile changes and verdicts, for the service to check against the session; one
    that does not gives the bare tile changes, which are then the session's traversal's (verdicts need
    the named form).
    """
    tiles = tile_changes_from_proto(request.tile_changes)
    verdicts = tuple(verdict_from_proto(v, f"verdicts[{i}]") for i, v in enumerate(request.verdicts))
    if not request.changes_traversal_id:
        if verdicts:
            raise InvalidArgument("changes_traversal_id", "verdicts need the traversal they are of")
        return tiles or None
    if not tiles and not verdicts:
        return None
    traversal_id = validate_id(request.changes_traversal_id, "changes_traversal_id")
    city = tiles[0].tile.city if tiles else verdicts[0].tile.city
    try:
        observed_ns = int(request.changes_observed_time_ns)
        return TraversalChanges(traversal_id, city, observed_ns, tiles, verdicts)
    except InvalidArgument as exc:
        raise InvalidArgument(f"tile_changes.{exc.field}", exc.message) from exc


def changes_to_request(
    request: maptile_pb2.CommitTraversalRequest, changes: TraversalChanges
) -> maptile_pb2.CommitTraversalRequest:
    """Put a traversal's changes and verdicts into its commit request (nothing for an empty document)."""
    if changes.tiles or changes.verdicts:
        request.tile_changes.extend(tile_changes_to_proto(changes))
        request.verdicts.extend(verdict_to_proto(v) for v in changes.verdicts)
        request.changes_traversal_id = changes.traversal_id
        request.changes_observed_time_ns = changes.observed_time_ns
    return request


def record_to_proto(doc: TraversalChanges, tiles: Iterable[TileKey]) -> maptile_pb2.ChangeRecord:
    """A traversal's committed changes in `tiles`, for `ListChanges`."""
    wanted = set(tiles)
    return maptile_pb2.ChangeRecord(
        traversal_id=doc.traversal_id,
        observed_time_ns=doc.observed_time_ns,
        tile_changes=[tile_change_to_proto(c) for c in doc.tiles if c.tile in wanted],
    )


def record_from_proto(message: maptile_pb2.ChangeRecord, field: str) -> TraversalChanges:
    """One validated `ListChanges` record (its tile changes only)."""
    tiles = tuple(
        tile_change_from_proto(m, f"{field}.tile_changes[{i}]") for i, m in enumerate(message.tile_changes)
    )
    if not tiles:
        raise InvalidArgument(f"{field}.tile_changes", "a record holds at least one tile change")
    traversal_id = validate_id(message.traversal_id, f"{field}.traversal_id")
    return TraversalChanges(traversal_id, tiles[0].tile.city, int(message.observed_time_ns), tiles)
