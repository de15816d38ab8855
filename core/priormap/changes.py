"""Map changes: what a new traversal found different from a tile's prior, and what retrieval drops.

When a traversal is built, the map builder compares it with the prior of every tile it saw (the other
traversals' layers) and commits, with its layers, one `TileChange` per tile where it found something:

- **removed**: prior voxels the new drive saw *through* (its depth at the voxel's pixel lies well
  beyond the voxel): the surface is gone. These voxels are listed (`contradicted_voxels`);
- **added**: new occupied space, confident new points where the prior, which saw that ground, had none;
- **appearance**: the ground is where it was but looks different (repainted or removed paint); its
  prior ground voxels are listed with the removed ones: their look is out of date.

Changed places are 0.5 m cells of the city frame (`cell = floor(xy / CHANGE_CELL_M)`); each cell carries
a bit mask of the kinds found in it. A tile's change score is the changed share of the area both the
prior and the new traversal observed.

Retrieval drops a stored point when a traversal that started *after* the point's layer contradicted
its voxel (saw through it, or saw its ground painted differently; `ContradictionIndex`): newer evidence
overrides older points, and a later drive that sees the object again brings it back with its own layer.
"""

from __future__ import annotations

import base64
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from priormap.errors import InvalidArgument
from priormap.mapformat import TILE_SIZE_M, VOXEL_SIZE_M, TileKey, validate_city, validate_id
from priormap.typing import NDArrayBool, NDArrayF32, NDArrayI64

CHANGE_FORMAT = "priormap-changes/1"
CHANGE_CELL_M = 0.5
CELLS_PER_TILE = round(TILE_SIZE_M / CHANGE_CELL_M)  # 100 x 100 cells per 50 m tile
VOXELS_PER_TILE = round(TILE_SIZE_M / VOXEL_SIZE_M)  # 250 x 250 voxel columns per tile

KIND_REMOVED = 1
KIND_ADDED = 2
KIND_APPEARANCE = 4
KIND_NAMES = {KIND_REMOVED: "removed", KIND_ADDED: "added", KIND_APPEARANCE: "appearance"}
ALL_KINDS = KIND_REMOVED | KIND_ADDED | KIND_APPEARANCE

# A tile holds at most CELLS_PER_TILE^2 cells; contradicted voxels are bounded like a layer's points.
MAX_CONTRADICTED_VOXELS = 1_000_000
_Z_OFFSET = 1 << 20  # voxel z index offset in a packed key (z within +-200 km)


def kind_names(mask: int) -> list[str]:
    """The names of the kinds set in a bit mask, in bit order."""
    return [name for bit, name in KIND_NAMES.items() if mask & bit]


def cells_of(xy_m: np.ndarray) -> NDArrayI64:
    """The 0.5 m change cells of city-frame points, (N, 2) int64 (float64 floor)."""
    return np.floor(np.asarray(xy_m, dtype=np.float64)[:, :2] / CHANGE_CELL_M).astype(np.int64)


def voxels_of(xyz_m: np.ndarray) -> NDArrayI64:
    """The 0.2 m map voxels of city-frame points, (N, 3) int64, as the map format computes them."""
    return np.floor(np.asarray(xyz_m, dtype=np.float64) / VOXEL_SIZE_M).astype(np.int64)


def pack_voxels(voxels: np.ndarray, tile: TileKey) -> NDArrayI64:
    """One int64 per voxel of a tile (x, y within the tile, |z| < 2^20): distinct voxels, distinct keys."""
    v = np.asarray(voxels, dtype=np.int64)
    lx = np.clip(v[:, 0] - tile.tx * VOXELS_PER_TILE, 0, VOXELS_PER_TILE - 1)  # float edge cases
    ly = np.clip(v[:, 1] - tile.ty * VOXELS_PER_TILE, 0, VOXELS_PER_TILE - 1)
    return (lx * VOXELS_PER_TILE + ly) * (2 * _Z_OFFSET) + (v[:, 2] + _Z_OFFSET)


def _encode(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).astype("<i4").tobytes()).decode("ascii")


def _decode(text: str, width: int, name: str) -> NDArrayI64:
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (ValueError, UnicodeEncodeError) as exc:
        raise InvalidArgument(name, "is not base64") from exc
    if len(raw) % (4 * width):
        raise InvalidArgument(name, f"{len(raw)} bytes is not a whole number of {width}-int32 rows")
    return np.frombuffer(raw, dtype="<i4").reshape(-1, width).astype(np.int64)


@dataclass(frozen=True, eq=False)
class TileChange:
    """What one traversal found changed in one tile.

    Attributes:
        tile: the tile.
        cells: (M, 2) int64 changed 0.5 m cells, each inside the tile, distinct.
        kinds: (M,) uint8 bit mask of `KIND_*` per cell.
        contradicted_voxels: (V, 3) int64 prior voxels a newer drive contradicted, inside the tile: seen
            through (removed surfaces) or ground whose paint went or came.
        observed_cells: cells of the tile that both the prior and the traversal observed.
    """

    tile: TileKey
    cells: NDArrayI64
    kinds: np.ndarray
    contradicted_voxels: NDArrayI64 = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    observed_cells: int = 0

    def __post_init__(self) -> None:
        cells = np.asarray(self.cells, dtype=np.int64).reshape(-1, 2)
        kinds = np.asarray(self.kinds, dtype=np.uint8).reshape(-1)
        voxels = np.asarray(self.contradicted_voxels, dtype=np.int64).reshape(-1, 3)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "kinds", kinds)
        object.__setattr__(self, "contradicted_voxels", voxels)
        self._check()

    def _check(self) -> None:
        t = self.tile
        if self.cells.shape[0] != self.kinds.shape[0]:
            raise InvalidArgument("kinds", f"{self.kinds.shape[0]} kinds for {self.cells.shape[0]} cells")
        if np.any(self.kinds == 0) or np.any(self.kinds & ~np.uint8(ALL_KINDS)):
            raise InvalidArgument("kinds", f"each cell needs a kind mask within {ALL_KINDS}")
        _cells_in_tile(self.cells, t, "cells")
        vx = self.contradicted_voxels[:, :2] - np.array([t.tx, t.ty]) * VOXELS_PER_TILE
        if np.any((vx < 0) | (vx >= VOXELS_PER_TILE)) or np.any(
            np.abs(self.contradicted_voxels[:, 2]) >= _Z_OFFSET
        ):
            raise InvalidArgument("contradicted_voxels", f"a voxel lies outside tile {t}")
        if len(self.contradicted_voxels) > MAX_CONTRADICTED_VOXELS:
            raise InvalidArgument("contradicted_voxels", f"more than {MAX_CONTRADICTED_VOXELS}")
        if not 0 <= self.observed_cells <= CELLS_PER_TILE**2:
            raise InvalidArgument(
                "observed_cells", f"{self.observed_cells} is outside [0, {CELLS_PER_TILE**2}]"
            )

    @property
    def changed_area_m2(self) -> float:
        """Area of the changed cells."""
        return float(self.cells.shape[0]) * CHANGE_CELL_M**2

    @property
    def score(self) -> float:
        """Changed share of the area both observed, in [0, 1] (0 when nothing was observed)."""
        return min(1.0, self.cells.shape[0] / self.observed_cells) if self.observed_cells else 0.0

    @property
    def kind_mask(self) -> int:
        """The kinds found anywhere in the tile."""
        return int(np.bitwise_or.reduce(self.kinds)) if self.kinds.size else 0

    def area_of(self, kind: int) -> float:
        """Changed area of one kind."""
        return float(np.count_nonzero(self.kinds & kind)) * CHANGE_CELL_M**2

    def to_json(self) -> dict[str, object]:
        """The stored form (arrays as base64 little-endian int32)."""
        return {
            "tx": self.tile.tx,
            "ty": self.tile.ty,
            "cells": _encode(self.cells),
            "kinds": base64.b64encode(self.kinds.astype(np.uint8).tobytes()).decode("ascii"),
            "contradicted_voxels": _encode(self.contradicted_voxels),
            "observed_cells": self.observed_cells,
            "score": self.score,
            "changed_area_m2": self.changed_area_m2,
            "kinds_found": kind_names(self.kind_mask),
        }

    @classmethod
    def from_json(cls, city: str, data: Mapping[str, object]) -> TileChange:
        """Parse the stored form (raises InvalidArgument on malformed input)."""
        try:
            tile = TileKey(city, int(str(data["tx"])), int(str(data["ty"])))
            kinds = np.frombuffer(base64.b64decode(str(data["kinds"]), validate=True), dtype=np.uint8)
            return cls(
                tile=tile,
                cells=_decode(str(data["cells"]), 2, "cells"),
                kinds=kinds,
                contradicted_voxels=_decode(str(data["contradicted_voxels"]), 3, "contradicted_voxels"),
                observed_cells=int(str(data["observed_cells"])),
            )
        except InvalidArgument:
            raise
        except (KeyError, ValueError, TypeError) as exc:
            raise InvalidArgument("changes", f"malformed tile change: {exc}") from exc


def _cells_in_tile(cells: NDArrayI64, tile: TileKey, name: str) -> NDArrayI64:
    """Distinct 0.5 m cells inside `tile` as (M, 2) int64 (InvalidArgument naming `name` otherwise)."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    local = cells - np.array([tile.tx, tile.ty]) * CELLS_PER_TILE
    if np.any((local < 0) | (local >= CELLS_PER_TILE)):
        raise InvalidArgument(name, f"a cell lies outside tile {tile}")
    if len(np.unique(local[:, 0] * CELLS_PER_TILE + local[:, 1])) != len(local):
        raise InvalidArgument(name, "cells repeat")
    return cells


@dataclass(frozen=True, eq=False)
class ChangeVerdict:
    """What a later traversal says of an earlier traversal's change in one tile, cell by cell.

    Attributes:
        traversal_id: the earlier traversal whose change is judged.
        tile: the tile of that change.
        confirmed: (K, 2) cells of that change the later traversal agrees with.
        refuted: (M, 2) cells it contradicts (none of them confirmed).
    """

    traversal_id: str
    tile: TileKey
    confirmed: NDArrayI64
    refuted: NDArrayI64

    def __post_init__(self) -> None:
        validate_id(self.traversal_id, "traversal_id")
        confirmed = _cells_in_tile(self.confirmed, self.tile, "confirmed")
        refuted = _cells_in_tile(self.refuted, self.tile, "refuted")
        both = np.concatenate([confirmed, refuted])
        if len(np.unique(both, axis=0)) != len(both):
            raise InvalidArgument("refuted", "a cell is both confirmed and refuted")
        object.__setattr__(self, "confirmed", confirmed)
        object.__setattr__(self, "refuted", refuted)

    def to_json(self) -> dict[str, object]:
        """The stored form (cells as base64 little-endian int32 pairs)."""
        return {
            "traversal_id": self.traversal_id,
            "tx": self.tile.tx,
            "ty": self.tile.ty,
            "confirmed": _encode(self.confirmed),
            "refuted": _encode(self.refuted),
        }

    @classmethod
    def from_json(cls, city: str, data: Mapping[str, object]) -> ChangeVerdict:
        """Parse the stored form (raises InvalidArgument on malformed input)."""
        try:
            return cls(
                traversal_id=str(data["traversal_id"]),
                tile=TileKey(city, int(str(data["tx"])), int(str(data["ty"]))),
                confirmed=_decode(str(data["confirmed"]), 2, "confirmed"),
                refuted=_decode(str(data["refuted"]), 2, "refuted"),
            )
        except InvalidArgument:
            raise
        except (KeyError, ValueError, TypeError) as exc:
            raise InvalidArgument("verdicts", f"malformed verdict: {exc}") from exc


@dataclass(frozen=True, eq=False)
class TraversalChanges:
    """Every tile change one traversal found, committed with its layers.

    Attributes:
        traversal_id: the traversal whose evidence this is.
        city: its city.
        observed_time_ns: when it saw the changes (its start time).
        tiles: one change per tile, distinct tiles of the city.
        verdicts: what this traversal says of earlier traversals' changes (`ChangeVerdict`), at most one
            per earlier traversal and tile, none of its own.
    """

    traversal_id: str
    city: str
    observed_time_ns: int
    tiles: tuple[TileChange, ...]
    verdicts: tuple[ChangeVerdict, ...] = ()

    def __post_init__(self) -> None:
        validate_id(self.traversal_id, "traversal_id")
        validate_city(self.city)
        if self.observed_time_ns < 0:
            raise InvalidArgument("observed_time_ns", "must be >= 0")
        keys = [c.tile for c in self.tiles]
        if any(k.city != self.city for k in keys):
            raise InvalidArgument("changes", f"a tile change is not in city {self.city}")
        if len(set(keys)) != len(keys):
            raise InvalidArgument("changes", "a tile has two changes")
        judged = [(v.traversal_id, v.tile) for v in self.verdicts]
        if any(tile.city != self.city for _, tile in judged):
            raise InvalidArgument("verdicts", f"a verdict is not in city {self.city}")
        if any(traversal_id == self.traversal_id for traversal_id, _ in judged):
            raise InvalidArgument("verdicts", "a traversal cannot judge its own changes")
        if len(set(judged)) != len(judged):
            raise InvalidArgument("verdicts", "an earlier change has two verdicts")

    def to_json(self) -> dict[str, object]:
        """The stored document."""
        return {
            "format": CHANGE_FORMAT,
            "traversal_id": self.traversal_id,
            "city": self.city,
            "observed_time_ns": self.observed_time_ns,
            "tiles": [c.to_json() for c in self.tiles],
            "verdicts": [v.to_json() for v in self.verdicts],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, object]) -> TraversalChanges:
        """Parse a stored document."""
        if data.get("format") != CHANGE_FORMAT:
            raise InvalidArgument("format", f"expected {CHANGE_FORMAT}, got {data.get('format')!r}")
        try:
            city = str(data["city"])
            raw = data["tiles"]
            verdicts = data.get("verdicts", [])  # absent in documents written before verdicts
            for name, entries in (("tiles", raw), ("verdicts", verdicts)):
                if not isinstance(entries, list) or not all(isinstance(e, Mapping) for e in entries):
                    raise InvalidArgument(name, "must be a list of objects")
            assert isinstance(raw, list) and isinstance(verdicts, list)
            return cls(
                traversal_id=str(data["traversal_id"]),
                city=city,
                observed_time_ns=int(str(data["observed_time_ns"])),
                tiles=tuple(TileChange.from_json(city, entry) for entry in raw),
                verdicts=tuple(ChangeVerdict.from_json(city, entry) for entry in verdicts),
            )
        except InvalidArgument:
            raise
        except (KeyError, ValueError, TypeError) as exc:
            raise InvalidArgument("changes", f"malformed changes document: {exc}") from exc


class ContradictionIndex:
    """Per tile, the latest time each voxel was contradicted; answers which stored points to drop."""

    def __init__(self, changes: Iterable[TraversalChanges] = ()) -> None:
        self._parts: dict[TileKey, list[tuple[NDArrayI64, int]]] = {}
        self._tables: dict[TileKey, tuple[NDArrayI64, NDArrayI64]] = {}
        for doc in changes:
            self.add(doc)

    def add(self, doc: TraversalChanges) -> None:
        """Take a traversal's contradicted voxels."""
        for change in doc.tiles:
            if len(change.contradicted_voxels):
                keys = pack_voxels(change.contradicted_voxels, change.tile)
                self._parts.setdefault(change.tile, []).append((keys, doc.observed_time_ns))
                self._tables.pop(change.tile, None)

    def tiles(self) -> list[TileKey]:
        """Tiles with contradicted voxels."""
        return sorted(self._parts)

    def latest_ns(self, tile: TileKey) -> int:
        """When a voxel of the tile was last contradicted (-1: never): no later layer loses a point."""
        return max((t for _, t in self._parts.get(tile, ())), default=-1)

    def _table(self, tile: TileKey) -> tuple[NDArrayI64, NDArrayI64] | None:
        if tile not in self._parts:
            return None
        if tile not in self._tables:
            keys = np.concatenate([k for k, _ in self._parts[tile]])
            times = np.concatenate([np.full(len(k), t, np.int64) for k, t in self._parts[tile]])
            order = np.lexsort((times, keys))
            keys, times = keys[order], times[order]
            last = np.r_[keys[1:] != keys[:-1], True]  # the latest time of each key
            self._tables[tile] = (keys[last], times[last])
        return self._tables[tile]

    def dropped(self, tile: TileKey, xyz_city: NDArrayF32, layer_start_ns: int) -> NDArrayBool | None:
        """Which of a layer's points a later traversal contradicted; None when none is."""
        table = self._table(tile)
        if table is None or not len(xyz_city):
            return None
        keys, times = table
        packed = pack_voxels(voxels_of(xyz_city), tile)
        pos = np.clip(np.searchsorted(keys, packed), 0, len(keys) - 1)
        drop = (keys[pos] == packed) & (times[pos] > layer_start_ns)
        return drop if drop.any() else None


def changes_since(
    docs: Sequence[TraversalChanges], since_ns: int = 0, min_score: float = 0.0
) -> list[tuple[TraversalChanges, TileChange]]:
    """The tile changes observed at or after `since_ns` with at least `min_score`, oldest first."""
    found = [
        (doc, change)
        for doc in docs
        if doc.observed_time_ns >= since_ns
        for change in doc.tiles
        if change.score >= min_score
    ]
    return sorted(found, key=lambda dc: (dc[0].observed_time_ns, dc[1].tile.tx, dc[1].tile.ty))


def _cell_key(cells: NDArrayI64) -> NDArrayI64:
    """One int64 per 0.5 m cell (x, y within +-2^31)."""
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    return (c[:, 0] << 32) + (c[:, 1] & 0xFFFFFFFF)


@dataclass(frozen=True)
class Confirmation:
    """The cells of an earlier change whose latest verdict confirms them, and since when.

    Attributes:
        cells: their cell keys (`_cell_key`), sorted.
        time_ns: when the earliest of them was confirmed (the judging traversal's observed time) and
            stayed so.
        traversal_id: the traversal that confirmed it then.
    """

    cells: NDArrayI64
    time_ns: int
    traversal_id: str


def confirmed_cells(docs: Iterable[TraversalChanges]) -> dict[tuple[str, TileKey], Confirmation]:
    """Per earlier change (traversal, tile) with a confirmed cell: which, and since when.

    Verdicts are taken in the order their traversals were observed (then by id), so a later drive's
    refutation undoes an earlier confirmation and the other way round; a cell confirmed again keeps the
    time it was first confirmed since its last refutation.
    """
    latest: dict[tuple[str, TileKey], dict[int, tuple[int, str] | None]] = {}
    for doc in sorted(docs, key=lambda d: (d.observed_time_ns, d.traversal_id)):
        for v in doc.verdicts:
            cells = latest.setdefault((v.traversal_id, v.tile), {})
            for key in _cell_key(v.confirmed).tolist():
                cells[key] = cells.get(key) or (doc.observed_time_ns, doc.traversal_id)
            cells.update(dict.fromkeys(_cell_key(v.refuted).tolist()))
    found = {}
    for judged, cells in latest.items():
        since = {key: when for key, when in cells.items() if when is not None}
        if since:
            first = min(since.values())
            found[judged] = Confirmation(np.array(sorted(since), dtype=np.int64), *first)
    return found


def confirmed_part(change: TileChange, confirmed: NDArrayI64) -> TileChange | None:
    """The part of `change` in its `confirmed` cells (`confirmed_cells` keys; None: no cell is)."""
    keep = np.isin(_cell_key(change.cells), confirmed)
    if not keep.any():
        return None
    voxel_centres = (change.contradicted_voxels[:, :2] + 0.5) * VOXEL_SIZE_M
    voxels_kept = np.isin(_cell_key(cells_of(voxel_centres)), _cell_key(change.cells[keep]))
    return TileChange(
        change.tile,
        change.cells[keep],
        change.kinds[keep],
        change.contradicted_voxels[voxels_kept],
        change.observed_cells,
    )


@dataclass(frozen=True)
class ConfirmedChange:
    """The confirmed part of an earlier traversal's change in one tile (`confirmed_changes`)."""

    doc: TraversalChanges
    change: TileChange
    confirmation: Confirmation


def confirmed_changes(
    docs: Sequence[TraversalChanges], since_ns: int = 0, min_score: float = 0.0
) -> list[ConfirmedChange]:
    """Each change cut to its confirmed cells, by confirmation time (those with none left out).

    Only changes confirmed at or after `since_ns` with at least `min_score` left are listed.
    """
    confirmations = confirmed_cells(docs)
    found = []
    for doc, change in changes_since(docs):
        confirmation = confirmations.get((doc.traversal_id, change.tile))
        if confirmation is None or confirmation.time_ns < since_ns:
            continue
        part = confirmed_part(change, confirmation.cells)
        if part is not None and part.score >= min_score:
            found.append(ConfirmedChange(doc, part, confirmation))
    return sorted(found, key=lambda c: (c.confirmation.time_ns, c.change.tile.tx, c.change.tile.ty))
