"""The prior-map query: which layers a vehicle may use, and the patch they give around an ego pose.

This module is the one implementation of retrieval. The map-tile service runs it over layers it
reads from the store; a vehicle that caches tiles runs it over its cache and gets identical points.

Query semantics (the paper's):
    * points with max(|x - t_x|, |y - t_y|) <= R in the city frame (an axis-aligned L-infinity square
      around the ego position t; comparisons in float64 of the stored float32 values);
    * traversals excluded when they belong to the current log, when their time span lies within
      `exclude_window_s` of the query time (distance from the query time to [start, end]), or when
      listed explicitly;
    * layer policy: all layers, or the k layers with the most points per tile;
    * output in the ego frame: `xyz_ego = ego_T_city(xyz_city)` with `transform_points_f32`;
    * optionally merged into voxels of the city frame (mean of every column).

Compaction. A tile may have a merged layer (one row per 0.2 m voxel, see `priormap.mapformat`) that
stands for the layers of the traversals it covers. A query reads it instead of those layers when it
keeps every one of them (none is excluded by the rules above), takes all layers and merges into no
other voxel size; otherwise it reads the per-traversal layers, so the exclusion rules stay exact. A
merged layer's rows are whole voxels, cropped by their mean position. Layers of traversals committed
after the compaction are read as they are, beside the merged layer.

Rows are ordered by tile (city, tx, ty), then by layer (traversal id, layer id; a merged layer first),
then by x within a layer, so the result is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import SE3, transform_points_f32
from priormap.mapformat import MAX_ABS_COORD_M, LayerRecord, TileKey, tile_span, validate_city
from priormap.row_bands import Crop, crop_rows
from priormap.typing import NDArrayAny, NDArrayF32, NDArrayI64
from priormap.voxel_merge import merge_voxels

PATCH_COLUMNS = ("xyz_ego", "confidence", "rgb", "descriptor")
# Per-voxel columns a query may ask for beside those (never returned unless asked): for a merged
# layer's voxel, the traversals that saw it and their first and last time; for a point of a
# traversal's own layer, 1 and that traversal's time span.
VOXEL_PATCH_COLUMNS = ("traversal_count", "first_seen_ns", "last_seen_ns")
KNOWN_PATCH_COLUMNS = PATCH_COLUMNS + VOXEL_PATCH_COLUMNS
# The weight of a merged layer's row in a query-time merge: the points it stands for.
WEIGHT_COLUMN = "merged_points"
DEFAULT_EXCLUDE_WINDOW_S = 120.0
MAX_RANGE_M = 500.0

MIN_MERGE_VOXEL_M = 0.01  # the smallest voxel a patch may be merged into
MAX_MERGE_VOXEL_M = 10.0


def check_merge_voxel_m(value: float) -> float:
    """A patch's merge edge: 0 (as stored) or within [MIN_MERGE_VOXEL_M, MAX_MERGE_VOXEL_M] metres.

    Raises:
        InvalidArgument: anything else (NaN included).
    """
    if not math.isfinite(value) or value < 0 or value > MAX_MERGE_VOXEL_M:
        raise InvalidArgument("merge_voxel_m", f"{value} is outside [0, {MAX_MERGE_VOXEL_M:g}] m")
    if 0 < value < MIN_MERGE_VOXEL_M:
        raise InvalidArgument("merge_voxel_m", f"{value} m voxels are too small (>= {MIN_MERGE_VOXEL_M})")
    return value


LayerPolicy = Literal["all", "largest_k"]


@dataclass(frozen=True, eq=False)
class PatchQuery:
    """A validated patch request.

    Attributes:
        city: city code.
        city_T_ego: ego pose.
        range_m: L-infinity half width R of the square in the city frame, in (0, MAX_RANGE_M].
        query_time_ns: time of the query; 0 disables the time-window exclusion.
        current_log_id: log of the querying drive (excluded); empty for none.
        exclude_window_s: traversals within this many seconds of the query time are excluded.
        exclude_traversal_ids: traversals excluded explicitly.
        layer_policy: "all" or "largest_k".
        k: layers per tile under "largest_k".
        merge_voxel_m: 0 for no merge, else the voxel edge of the merge.
        columns: output columns, a subset of KNOWN_PATCH_COLUMNS that includes xyz_ego.
        keep_contradicted: keep the points a later traversal contradicted (`priormap.changes`); by
            default the service leaves them out.
    """

    city: str
    city_T_ego: SE3
    range_m: float
    query_time_ns: int = 0
    current_log_id: str = ""
    exclude_window_s: float = DEFAULT_EXCLUDE_WINDOW_S
    exclude_traversal_ids: frozenset[str] = frozenset()
    layer_policy: LayerPolicy = "all"
    k: int = 0
    merge_voxel_m: float = 0.0
    columns: tuple[str, ...] = PATCH_COLUMNS
    keep_contradicted: bool = False
    max_range_m: float = field(default=MAX_RANGE_M, repr=False)

    def __post_init__(self) -> None:
        validate_city(self.city)
        if not isinstance(self.city_T_ego, SE3):
            raise InvalidArgument("city_T_ego", "expected an SE3 pose")
        if float(np.max(np.abs(self.city_T_ego.translation))) > MAX_ABS_COORD_M:
            raise InvalidArgument(
                "city_T_ego.translation",
                f"{self.city_T_ego.translation.tolist()} is outside the world a map holds "
                f"(+-{MAX_ABS_COORD_M:g} m)",
            )
        if not math.isfinite(self.range_m) or self.range_m <= 0 or self.range_m > self.max_range_m:
            raise InvalidArgument("range_m", f"{self.range_m} is outside (0, {self.max_range_m:g}] m")
        if self.query_time_ns < 0:
            raise InvalidArgument("query_time_ns", "must be >= 0")
        if not math.isfinite(self.exclude_window_s) or self.exclude_window_s < 0:
            raise InvalidArgument("exclude_window_s", f"{self.exclude_window_s} must be a finite value >= 0")
        if self.layer_policy not in ("all", "largest_k"):
            raise InvalidArgument("layer_policy", f"unknown policy {self.layer_policy!r}")
        if self.layer_policy == "largest_k" and self.k <= 0:
            raise InvalidArgument("k", "must be >= 1 with the largest_k policy")
        check_merge_voxel_m(self.merge_voxel_m)
        unknown = [c for c in self.columns if c not in KNOWN_PATCH_COLUMNS]
        if unknown:
            raise InvalidArgument(
                "columns", f"unknown column {unknown[0]!r}; known: {', '.join(KNOWN_PATCH_COLUMNS)}"
            )
        if "xyz_ego" not in self.columns:
            raise InvalidArgument("columns", "xyz_ego is always returned; include it")
        object.__setattr__(self, "columns", tuple(c for c in KNOWN_PATCH_COLUMNS if c in self.columns))

    @property
    def center_xy(self) -> tuple[float, float]:
        """The ego position in the city frame."""
        t = self.city_T_ego.translation
        return float(t[0]), float(t[1])

    def stored_columns(self) -> tuple[str, ...]:
        """Stored columns this query reads (of a merged layer; `columns_to_read` says per layer)."""
        return tuple("xyz_city" if c == "xyz_ego" else c for c in self.columns)


def columns_to_read(layer: LayerRecord, query: PatchQuery) -> tuple[str, ...]:
    """The stored columns of `layer` that the query needs.

    A traversal's own layer stores no per-voxel columns (retrieval fills them in); a merged layer adds
    its weights when the query merges voxels.
    """
    names = query.stored_columns()
    if not layer.is_merged:
        return tuple(n for n in names if n not in VOXEL_PATCH_COLUMNS)
    return (*names, WEIGHT_COLUMN) if query.merge_voxel_m > 0 else names


def is_excluded(layer: LayerRecord, query: PatchQuery) -> bool:
    """Whether the query's exclusion rules drop this layer's traversal."""
    if layer.traversal_id in query.exclude_traversal_ids:
        return True
    if query.current_log_id and layer.log_id == query.current_log_id:
        return True
    if query.query_time_ns > 0 and query.exclude_window_s > 0:
        t = query.query_time_ns
        gap_ns = max(layer.start_time_ns - t, t - layer.end_time_ns, 0)
        if gap_ns <= query.exclude_window_s * 1e9:
            return True
    return False


@dataclass(frozen=True, eq=False)
class MergedTile:
    """A tile's merged layer with the per-traversal layers it stands for and those it does not cover.

    Attributes:
        layer: the merged layer (`covers` names its traversals).
        covered: the per-traversal layers it stands for (each its traversal's current layer of the tile).
        uncovered: the tile's other layers (traversals committed after the compaction).
        voxel_m: edge of its voxels.
    """

    layer: LayerRecord
    covered: tuple[LayerRecord, ...]
    uncovered: tuple[LayerRecord, ...]
    voxel_m: float
    _traversal_ids: frozenset[str] = field(init=False, repr=False)
    _log_ids: frozenset[str] = field(init=False, repr=False)
    _starts_ns: NDArrayI64 = field(init=False, repr=False)
    _ends_ns: NDArrayI64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.covered:
            raise InvalidArgument("covered", "a merged layer stands for at least one layer")
        object.__setattr__(self, "_traversal_ids", frozenset(r.traversal_id for r in self.covered))
        object.__setattr__(self, "_log_ids", frozenset(r.log_id for r in self.covered))
        object.__setattr__(self, "_starts_ns", np.array([r.start_time_ns for r in self.covered], np.int64))
        object.__setattr__(self, "_ends_ns", np.array([r.end_time_ns for r in self.covered], np.int64))

    def stands_for(self, query: PatchQuery) -> bool:
        """Whether the query may read the merged layer instead of the layers it covers.

        True when the query keeps every covered traversal (decided exactly as `is_excluded` does, in
        one vectorised test instead of one call per traversal), takes all layers and merges into no
        voxel size but the merged layer's.
        """
        if query.layer_policy != "all" or query.merge_voxel_m not in (0.0, self.voxel_m):
            return False
        if not self._traversal_ids.isdisjoint(query.exclude_traversal_ids):
            return False
        if query.current_log_id and query.current_log_id in self._log_ids:
            return False
        if query.query_time_ns > 0 and query.exclude_window_s > 0:
            t = query.query_time_ns
            gaps = np.maximum(np.maximum(self._starts_ns - t, t - self._ends_ns), 0)
            # An integer gap <= a float window iff gap <= floor(window): the comparison stays exact.
            if int(gaps.min()) <= math.floor(query.exclude_window_s * 1e9):
                return False
        return True


def select_layers(
    layers_by_tile: Mapping[TileKey, Sequence[LayerRecord]],
    query: PatchQuery,
    merged_by_tile: Mapping[TileKey, MergedTile] | None = None,
) -> tuple[list[LayerRecord], list[str], int]:
    """Apply tile selection, exclusion and the layer policy.

    Args:
        layers_by_tile: committed layers of the query's city, by tile.
        query: the request.
        merged_by_tile: merged layers of the city's compacted tiles (see the module docstring).

    Returns:
        (selected layers in output order, sorted ids of excluded traversals, tiles considered).
    """
    cx, cy = query.center_xy
    selected: list[LayerRecord] = []
    excluded: set[str] = set()
    considered = 0
    for tile in tiles_in_range(layers_by_tile, query.city, cx, cy, query.range_m):
        candidates = layers_by_tile[tile]
        if not candidates:
            continue
        considered += 1
        kept = []
        merged = merged_by_tile.get(tile) if merged_by_tile else None
        if merged is not None and merged.stands_for(query):
            candidates = merged.uncovered
            if _bbox_reaches(merged.layer.bbox, cx, cy, query.range_m):
                kept.append(merged.layer)
        for layer in candidates:
            if is_excluded(layer, query):
                excluded.add(layer.traversal_id)
            elif _bbox_reaches(layer.bbox, cx, cy, query.range_m):
                kept.append(layer)
        if query.layer_policy == "largest_k":
            kept.sort(key=lambda rec: (-rec.point_count, rec.traversal_id, rec.layer_id))
            kept = kept[: query.k]
        kept.sort(key=lambda rec: (rec.traversal_id, rec.layer_id))
        selected.extend(kept)
    return selected, sorted(excluded), considered


def tiles_in_range(
    layers_by_tile: Mapping[TileKey, object], city: str, cx: float, cy: float, r: float
) -> list[TileKey]:
    """The tiles of `layers_by_tile` that can hold a point of the L-infinity square, in TileKey order.

    Costs the smaller of the square's tile count and the map's, never more: a wide square over a
    small map walks the map's tiles instead of enumerating the square.
    """
    span = tile_span(city, cx, cy, r)
    if span.count <= len(layers_by_tile):
        return [key for key in span.tiles() if key in layers_by_tile]
    return sorted(key for key in layers_by_tile if key in span)


def _bbox_reaches(bbox: tuple[float, float, float, float], cx: float, cy: float, r: float) -> bool:
    """Whether any point inside bbox can satisfy the L-infinity test (exact on the bbox corners)."""
    x0, y0, x1, y1 = bbox
    x_ok = (abs(x0 - cx) <= r) or (abs(x1 - cx) <= r) or (x0 <= cx <= x1)
    y_ok = (abs(y0 - cy) <= r) or (abs(y1 - cy) <= r) or (y0 <= cy <= y1)
    return x_ok and y_ok


@dataclass(frozen=True)
class PatchLayer:
    """Rows [row_offset, row_offset + point_count) of a patch came from this layer."""

    layer: LayerRecord
    row_offset: int
    point_count: int


@dataclass(frozen=True, eq=False)
class Patch:
    """Prior-map points around an ego pose, in the ego frame.

    Attributes:
        columns: name -> array; xyz_ego (N, 3) float32, confidence (N,) float16, rgb (N, 3) uint8,
            descriptor (N, D) float16, traversal_count (N,) uint32, first_seen_ns and last_seen_ns
            (N,) int64 (only the requested ones).
        layers: where each layer's rows are (empty when merged); a merged layer's record names the
            traversals it covers.
        merged: whether points were merged into voxels across layers at query time.
        excluded_traversal_ids: traversals dropped by the exclusion rules.
        tiles_considered: tiles with layers inside the query square.
    """

    columns: dict[str, NDArrayAny]
    layers: tuple[PatchLayer, ...] = ()
    merged: bool = False
    excluded_traversal_ids: tuple[str, ...] = ()
    tiles_considered: int = 0

    @property
    def point_count(self) -> int:
        """N."""
        return int(self.columns["xyz_ego"].shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of all column arrays."""
        return sum(int(a.nbytes) for a in self.columns.values())

    @classmethod
    def empty(cls, descriptor_dim: int, columns: Iterable[str] = PATCH_COLUMNS) -> Patch:
        """A patch with no points (the perception model then runs camera-only)."""
        return cls(_allocate(0, descriptor_dim, tuple(columns)))


def column_layout(descriptor_dim: int) -> dict[str, tuple[type[np.generic], tuple[int, ...]]]:
    """Column -> (dtype, shape after the row axis), for patch columns and the stored ones they come from."""
    return {
        "xyz_ego": (np.float32, (3,)),
        "xyz_city": (np.float32, (3,)),
        "confidence": (np.float16, ()),
        "rgb": (np.uint8, (3,)),
        "descriptor": (np.float16, (descriptor_dim,)),
        "traversal_count": (np.uint32, ()),
        "first_seen_ns": (np.int64, ()),
        "last_seen_ns": (np.int64, ()),
        WEIGHT_COLUMN: (np.uint32, ()),
    }


def _allocate(n: int, descriptor_dim: int, columns: tuple[str, ...]) -> dict[str, NDArrayAny]:
    layout = column_layout(descriptor_dim)
    return {c: np.empty((n, *layout[c][1]), dtype=layout[c][0]) for c in columns}


def voxel_default(layer: LayerRecord, name: str) -> int:
    """A per-voxel column of a traversal's own point: one traversal, one point, its time span."""
    if layer.is_merged:
        raise InvalidArgument(name, f"merged layer {layer.layer_id} lacks the column")
    if name in ("traversal_count", WEIGHT_COLUMN):
        return 1
    if name == "first_seen_ns":
        return layer.start_time_ns
    if name == "last_seen_ns":
        return layer.end_time_ns
    raise InvalidArgument(name, f"layer {layer.layer_id} lacks the column")


@dataclass(frozen=True, eq=False)
class PatchPlan:
    """The crops of a patch, computed before any point is copied (so a stream can send a header first)."""

    query: PatchQuery
    sources: tuple[tuple[LayerRecord, Mapping[str, NDArrayAny]], ...]
    crops: tuple[Crop, ...]
    descriptor_dim: int
    excluded_traversal_ids: tuple[str, ...]
    tiles_considered: int

    @property
    def point_count(self) -> int:
        """Rows of the patch (before any merge)."""
        return sum(c.count for c in self.crops)

    def layers(self) -> tuple[PatchLayer, ...]:
        """Row ranges of every layer that contributes points."""
        placed, row = [], 0
        for (layer, _), crop in zip(self.sources, self.crops, strict=True):
            if crop.count:
                placed.append(PatchLayer(layer, row, crop.count))
                row += crop.count
        return tuple(placed)

    def column_shapes(self) -> dict[str, tuple[type[np.generic], tuple[int, ...]]]:
        """Output column -> (dtype, shape after the row axis)."""
        layout = column_layout(self.descriptor_dim)
        return {c: layout[c] for c in self.query.columns}

    def iter_layers(
        self, scratch: ScratchColumns | None = None
    ) -> Iterator[tuple[PatchLayer, dict[str, NDArrayAny]]]:
        """Each contributing layer's rows of the patch, cropped and in the ego frame, in order.

        With `scratch`, the arrays of a layer are views of its buffers and the next layer overwrites
        them: a consumer that keeps them past the next step must copy them (a stream encodes them first).
        """
        ego_T_city = self.query.city_T_ego.inverse()
        layout = column_layout(self.descriptor_dim)
        placed = iter(self.layers())
        for (layer, cols), crop in zip(self.sources, self.crops, strict=True):
            if crop.count == 0:
                continue
            out: dict[str, NDArrayAny] = {}
            for name in self.query.columns:
                dtype, tail = layout[name]
                shape = (crop.count, *tail)
                part = np.empty(shape, dtype) if scratch is None else scratch.get(name, dtype, shape)
                if name == "xyz_ego":
                    _fill_ego_rows(part, cols["xyz_city"], crop, ego_T_city)
                else:
                    _fill_rows(part, layer, cols, name, crop)
                out[name] = part
            yield next(placed), out


class ScratchColumns:
    """Buffers reused from layer to layer of a stream, one per column, grown to the largest layer.

    Cropping into memory already touched costs a plain copy, where a new array of a few MB costs page
    faults as well.
    """

    def __init__(self) -> None:
        self._raw: dict[str, NDArrayAny] = {}

    def get(self, name: str, dtype: type[np.generic], shape: tuple[int, ...]) -> NDArrayAny:
        """An array of `shape` over the column's buffer (its previous contents are overwritten next)."""
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize
        raw = self._raw.get(name)
        if raw is None or raw.nbytes < nbytes:
            raw = self._raw[name] = np.empty(max(nbytes, 1), np.uint8)
        return raw[:nbytes].view(dtype).reshape(shape)


def _fill_rows(
    dst: NDArrayAny, layer: LayerRecord, cols: Mapping[str, NDArrayAny], name: str, crop: Crop
) -> None:
    """Write the cropped rows of a stored column (or of its per-voxel default) into `dst`."""
    stored = cols.get(name)
    if stored is None:
        dst[...] = voxel_default(layer, name)
        return
    row = 0
    for start, stop, mask in crop.segments:
        count = stop - start if mask is None else int(np.count_nonzero(mask))
        if mask is None:
            dst[row : row + count] = stored[start:stop]
        else:
            np.compress(mask, stored[start:stop], axis=0, out=dst[row : row + count])
        row += count


def _fill_ego_rows(dst: NDArrayF32, xyz_city: NDArrayF32, crop: Crop, ego_T_city: SE3) -> None:
    """Write the cropped rows of a layer's city positions into `dst`, moved to the ego frame (one pass)."""
    from priormap.point_kernels import NO_MASK, gather_transform  # numba loads on the first patch

    src, out = np.ascontiguousarray(xyz_city).reshape(-1), dst.reshape(-1)
    r, t = ego_T_city.rotation, ego_T_city.translation
    row = 0
    for start, stop, mask in crop.segments:
        row = gather_transform(src, start, stop, NO_MASK if mask is None else mask, r, t, out, row)


def plan_patch(
    sources: Sequence[tuple[LayerRecord, Mapping[str, NDArrayAny]]],
    query: PatchQuery,
    descriptor_dim: int,
    excluded_traversal_ids: Sequence[str] = (),
    tiles_considered: int = 0,
) -> PatchPlan:
    """Crop every selected layer to the query square (row ranges and masks only)."""
    cx, cy = query.center_xy
    crops = []
    for layer, cols in sources:
        if "descriptor" in query.columns and cols["descriptor"].shape[1] != descriptor_dim:
            raise InvalidArgument("descriptor", f"layer {layer.layer_id} has D={cols['descriptor'].shape[1]}")
        xyz = cols["xyz_city"]
        crops.append(crop_rows(xyz, layer.bbox, layer.bands, layer.tile.ty, cx, cy, query.range_m))
    return PatchPlan(
        query, tuple(sources), tuple(crops), descriptor_dim, tuple(excluded_traversal_ids), tiles_considered
    )


def assemble_patch(
    sources: Sequence[tuple[LayerRecord, Mapping[str, NDArrayAny]]],
    query: PatchQuery,
    descriptor_dim: int,
    excluded_traversal_ids: Sequence[str] = (),
    tiles_considered: int = 0,
) -> Patch:
    """Crop the selected layers to the query square, move them to the ego frame and concatenate.

    Args:
        sources: (layer, stored columns) in output order, as chosen by `select_layers`; the stored
            columns must include those `query.stored_columns()` names.
        query: the request.
        descriptor_dim: D of the map (used for an empty result and checked against each layer).
        excluded_traversal_ids: reported back in the patch.
        tiles_considered: reported back in the patch.

    Returns:
        The patch (merged into voxels when the query asks for it).
    """
    plan = plan_patch(sources, query, descriptor_dim, excluded_traversal_ids, tiles_considered)
    if query.merge_voxel_m > 0:
        return _assemble_merged(plan)
    out = _allocate(plan.point_count, descriptor_dim, query.columns)
    ego_T_city = query.city_T_ego.inverse()
    row = 0
    for (layer, cols), crop in zip(plan.sources, plan.crops, strict=True):
        if crop.count == 0:
            continue
        for name, column in out.items():
            rows = column[row : row + crop.count]
            if name == "xyz_ego":
                _fill_ego_rows(rows, cols["xyz_city"], crop, ego_T_city)
            else:
                _fill_rows(rows, layer, cols, name, crop)
        row += crop.count
    return Patch(out, plan.layers(), False, plan.excluded_traversal_ids, plan.tiles_considered)


def _assemble_merged(plan: PatchPlan) -> Patch:
    """The plan's rows merged into voxels of the query's size (a plain read where layers already are)."""
    query = plan.query
    contributing = [layer for (layer, _), crop in zip(plan.sources, plan.crops, strict=True) if crop.count]
    weighted = any(layer.is_merged for layer in contributing)
    wanted = (
        "xyz_city",
        *[c for c in query.columns if c != "xyz_ego"],
        *([WEIGHT_COLUMN] if weighted else []),
    )
    out = _allocate(plan.point_count, plan.descriptor_dim, wanted)
    sources_of_rows = np.empty(plan.point_count, np.int64)  # (N,) index of each row's layer
    row = 0
    for index, ((layer, cols), crop) in enumerate(zip(plan.sources, plan.crops, strict=True)):
        if crop.count == 0:
            continue
        for name in wanted:
            _fill_rows(out[name][row : row + crop.count], layer, cols, name, crop)
        sources_of_rows[row : row + crop.count] = index
        row += crop.count
    xyz_city = out.pop("xyz_city")
    excluded, considered = plan.excluded_traversal_ids, plan.tiles_considered
    if contributing and all(layer.is_merged for layer in contributing):
        # Every row already is a voxel of the query's size: the merged layers are the merge.
        out.pop(WEIGHT_COLUMN)
        return _merged_patch(xyz_city, out, query, excluded, considered)
    weights = out.pop(WEIGHT_COLUMN) if weighted else None
    merged = merge_voxels(xyz_city, out, query.merge_voxel_m, weights=weights, sources=sources_of_rows)
    return _merged_patch(merged.pop("xyz_city"), merged, query, excluded, considered)


def _merged_patch(
    xyz_city: NDArrayF32,
    others: dict[str, NDArrayAny],
    query: PatchQuery,
    excluded: Sequence[str],
    tiles_considered: int,
) -> Patch:
    columns: dict[str, NDArrayAny] = {"xyz_ego": transform_points_f32(query.city_T_ego.inverse(), xyz_city)}
    columns.update(others)
    return Patch({c: columns[c] for c in query.columns}, (), True, tuple(excluded), tiles_considered)


__all__ = [
    "DEFAULT_EXCLUDE_WINDOW_S",
    "KNOWN_PATCH_COLUMNS",
    "PATCH_COLUMNS",
    "VOXEL_PATCH_COLUMNS",
    "MergedTile",
    "Patch",
    "PatchLayer",
    "PatchPlan",
    "PatchQuery",
    "assemble_patch",
    "column_layout",
    "columns_to_read",
    "crop_rows",
    "is_excluded",
    "plan_patch",
    "select_layers",
]
