"""Zenoh key expressions of priormap, defined once."""

from __future__ import annotations

from priormap.mapformat import TileKey

MAPTILE_PREFIX = "priormap/v1/maptile"
# A `tile updated` event per changed tile: priormap/v1/maptile/tiles/<city>/<tx>/<ty> (JSON payload).
TILE_EVENTS = f"{MAPTILE_PREFIX}/tiles"
TILE_EVENTS_ALL = f"{TILE_EVENTS}/**"
# A `tile changed` event per tile a commit's map changes name (`priormap.changes`), after its `tile
# updated` events: priormap/v1/maptile/changes/<city>/<tx>/<ty> (JSON: traversal_id, score, kinds, ...).
CHANGE_EVENTS = f"{MAPTILE_PREFIX}/changes"
CHANGE_EVENTS_ALL = f"{CHANGE_EVENTS}/**"
# Queryable answering patch queries: payload = serialized PatchRequest, reply = patch blob.
PATCH_QUERYABLE = f"{MAPTILE_PREFIX}/patch"

MAPBUILDER_PREFIX = "priormap/v1/mapbuilder"
JOB_SUBMIT = f"{MAPBUILDER_PREFIX}/jobs/submit"
JOB_EVENTS = f"{MAPBUILDER_PREFIX}/jobs/events"


def tile_event_key(tile: TileKey) -> str:
    """Key of the `tile updated` event of one tile."""
    return f"{TILE_EVENTS}/{tile.city}/{tile.tx}/{tile.ty}"


def parse_tile_event_key(key: str, prefix: str = TILE_EVENTS) -> TileKey:
    """Inverse of `tile_event_key` (of `change_event_key` with `prefix=CHANGE_EVENTS`)."""
    prefix += "/"
    if not key.startswith(prefix):
        raise ValueError(f"not a tile event key: {key}")
    city, tx, ty = key[len(prefix) :].split("/")
    return TileKey(city, int(tx), int(ty))


def change_event_key(tile: TileKey) -> str:
    """Key of the `tile changed` event of one tile."""
    return f"{CHANGE_EVENTS}/{tile.city}/{tile.tx}/{tile.ty}"
