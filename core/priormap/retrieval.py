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

Rows are ordered by tile (city, tx, ty), then by layer (traversal id, layer id), then by x within a
layer, so the result is deterministic.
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
from priormap.typing import NDArrayAny, NDArrayBool, NDArrayF32

PATCH_COLUMNS = ("xyz_ego", "confidence", "rgb", "descriptor")
DEFAULT_EXCLUDE_WINDOW_S = 120.0
MAX_RANGE_M = 500.0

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
        columns: output columns, a subset of PATCH_COLUMNS that includes xyz_ego.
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
        if not math.isfinite(self.merge_voxel_m) or self.merge_voxel_m < 0 or self.merge_voxel_m > 10:
            raise InvalidArgument("merge_voxel_m", f"{self.merge_voxel_m} is outside [0, 10] m")
        if 0 < self.merge_voxel_m < 0.01:
            raise InvalidArgument("merge_voxel_m", f"{self.merge_voxel_m} m voxels are too small (>= 0.01)")
        unknown = [c for c in self.columns if c not in PATCH_COLUMNS]
        if unknown:
            raise InvalidArgument(
                "columns", f"unknown column {unknown[0]!r}; known: {', '.join(PATCH_COLUMNS)}"
            )
        if "xyz_ego" not in self.columns:
            raise InvalidArgument("columns", "xyz_ego is always returned; include it")
        object.__setattr__(self, "columns", tuple(c for c in PATCH_COLUMNS if c in self.columns))

    @property
    def center_xy(self) -> tuple[float, float]:
        """The ego position in the city frame."""
        t = self.city_T_ego.translation
        return float(t[0]), float(t[1])

    def stored_columns(self) -> tuple[str, ...]:
        """Stored columns this query reads."""
        names = {"xyz_ego": "xyz_city", "confidence": "confidence", "rgb": "rgb", "descriptor": "descriptor"}
        return tuple(names[c] for c in self.columns)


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


def select_layers(
    layers_by_tile: Mapping[TileKey, Sequence[LayerRecord]], query: PatchQuery
) -> tuple[list[LayerRecord], list[str], int]:
    """Apply tile selection, exclusion and the layer policy.

    Args:
        layers_by_tile: committed layers of the query's city, by tile.
        query: the request.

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
            descriptor (N, D) float16 (only the requested ones).
        layers: where each layer's rows are (empty when merged).
        merged: whether points were merged into voxels across layers.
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


def _allocate(n: int, descriptor_dim: int, columns: tuple[str, ...]) -> dict[str, NDArrayAny]:
    shapes: dict[str, tuple[tuple[int, ...], type[np.generic]]] = {
        "xyz_ego": ((n, 3), np.float32),
        "confidence": ((n,), np.float16),
        "rgb": ((n, 3), np.uint8),
        "descriptor": ((n, descriptor_dim), np.float16),
    }
    return {c: np.empty(shapes[c][0], dtype=shapes[c][1]) for c in columns}


@dataclass(frozen=True)
class _Crop:
    start: int
    stop: int
    mask: NDArrayBool | None  # over rows [start, stop); None: all of them
    count: int


def crop_rows(
    xyz_city: NDArrayF32, bbox: tuple[float, float, float, float], cx: float, cy: float, r: float
) -> _Crop:
    """Rows of an x-sorted layer inside the L-infinity square, as a row range and an optional mask."""
    n = int(xyz_city.shape[0])
    x0, y0, x1, y1 = bbox
    x_inside = abs(x0 - cx) <= r and abs(x1 - cx) <= r
    y_inside = abs(y0 - cy) <= r and abs(y1 - cy) <= r
    start, stop = 0, n
    if not x_inside:
        x = xyz_city[:, 0]
        # A coarse window by binary search, then the exact float64 test inside it. The test is
        # monotone in x (rounding is monotone), so the rows that pass form one contiguous run.
        # The margin exceeds the float32 rounding of the bounds at any coordinate of the map.
        margin = 1e-3 * max(1.0, r) + 4.0 * float(np.spacing(np.float32(abs(cx) + r)))
        lo = int(np.searchsorted(x, np.float32(cx - r - margin), side="left"))
        hi = int(np.searchsorted(x, np.float32(cx + r + margin), side="right"))
        passing = np.flatnonzero(np.abs(x[lo:hi].astype(np.float64) - cx) <= r)
        if passing.size == 0:
            return _Crop(0, 0, None, 0)
        start, stop = lo + int(passing[0]), lo + int(passing[-1]) + 1
    if y_inside:
        return _Crop(start, stop, None, stop - start)
    mask = np.abs(xyz_city[start:stop, 1].astype(np.float64) - cy) <= r
    count = int(np.count_nonzero(mask))
    if count == stop - start:
        return _Crop(start, stop, None, count)
    return _Crop(start, stop, mask, count)


@dataclass(frozen=True, eq=False)
class PatchPlan:
    """The crops of a patch, computed before any point is copied (so a stream can send a header first)."""

    query: PatchQuery
    sources: tuple[tuple[LayerRecord, Mapping[str, NDArrayAny]], ...]
    crops: tuple[_Crop, ...]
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
        shapes: dict[str, tuple[type[np.generic], tuple[int, ...]]] = {
            "xyz_ego": (np.float32, (3,)),
            "confidence": (np.float16, ()),
            "rgb": (np.uint8, (3,)),
            "descriptor": (np.float16, (self.descriptor_dim,)),
        }
        return {c: shapes[c] for c in self.query.columns}

    def iter_layers(self) -> Iterator[tuple[PatchLayer, dict[str, NDArrayAny]]]:
        """Each contributing layer's rows of the patch, cropped and in the ego frame, in order."""
        ego_T_city = self.query.city_T_ego.inverse()
        placed = iter(self.layers())
        for (_layer, cols), crop in zip(self.sources, self.crops, strict=True):
            if crop.count == 0:
                continue
            out: dict[str, NDArrayAny] = {}
            for name in self.query.columns:
                stored = cols["xyz_city" if name == "xyz_ego" else name][crop.start : crop.stop]
                part = stored if crop.mask is None else np.compress(crop.mask, stored, axis=0)
                out[name] = transform_points_f32(ego_T_city, part) if name == "xyz_ego" else part
            yield next(placed), out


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
        crops.append(crop_rows(cols["xyz_city"], layer.bbox, cx, cy, query.range_m))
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
    total = plan.point_count
    wanted = ("xyz_city", *[c for c in query.columns if c != "xyz_ego"])
    widths = {
        "xyz_city": (np.float32, (3,)),
        "confidence": (np.float16, ()),
        "rgb": (np.uint8, (3,)),
        "descriptor": (np.float16, (descriptor_dim,)),
    }
    out: dict[str, NDArrayAny] = {}
    for name in wanted:
        dtype, tail = widths[name]
        out[name] = np.empty((total, *tail), dtype=dtype)
    row = 0
    for (_layer, cols), crop in zip(plan.sources, plan.crops, strict=True):
        if crop.count == 0:
            continue
        for name in wanted:
            src = cols[name][crop.start : crop.stop]
            dst = out[name][row : row + crop.count]
            if crop.mask is None:
                dst[...] = src
            else:
                np.compress(crop.mask, src, axis=0, out=dst)
        row += crop.count
    xyz_city = out.pop("xyz_city")
    if query.merge_voxel_m > 0:
        return _merged_patch(xyz_city, out, query, descriptor_dim, excluded_traversal_ids, tiles_considered)
    columns: dict[str, NDArrayAny] = {"xyz_ego": transform_points_f32(query.city_T_ego.inverse(), xyz_city)}
    columns.update(out)
    return Patch(
        {c: columns[c] for c in query.columns},
        plan.layers(),
        False,
        tuple(excluded_traversal_ids),
        tiles_considered,
    )


def _merged_patch(
    xyz_city: NDArrayF32,
    others: dict[str, NDArrayAny],
    query: PatchQuery,
    descriptor_dim: int,
    excluded: Sequence[str],
    tiles_considered: int,
) -> Patch:
    merged = merge_voxels(xyz_city, others, query.merge_voxel_m)
    xyz = merged.pop("xyz_city")
    columns: dict[str, NDArrayAny] = {"xyz_ego": transform_points_f32(query.city_T_ego.inverse(), xyz)}
    columns.update(merged)
    return Patch({c: columns[c] for c in query.columns}, (), True, tuple(excluded), tiles_considered)


def voxel_keys(xyz: NDArrayF32, voxel_m: float) -> NDArrayAny:
    """Integer voxel coordinates floor(p / voxel_m), computed in float64, as an (N, 3) int64 array."""
    return np.floor(xyz.astype(np.float64) / voxel_m).astype(np.int64)


def merge_voxels(
    xyz_city: NDArrayF32, columns: Mapping[str, NDArrayAny], voxel_m: float
) -> dict[str, NDArrayAny]:
    """Average every column over the points of each voxel of edge `voxel_m` (city-frame grid).

    Means are accumulated in float64; rgb is rounded to the nearest integer (ties to even), the
    float16 columns are rounded from the float64 mean. Output rows are sorted by voxel key (x, y, z).

    Args:
        xyz_city: (N, 3) float32 positions.
        columns: other columns with N rows (confidence, rgb, descriptor; any subset).
        voxel_m: voxel edge in metres.

    Returns:
        The merged columns, including xyz_city (mean position of each voxel's points).
    """
    n = int(xyz_city.shape[0])
    if n == 0:
        empty: dict[str, NDArrayAny] = {"xyz_city": xyz_city.copy()}
        empty.update({k: v.copy() for k, v in columns.items()})
        return empty
    keys = voxel_keys(xyz_city, voxel_m)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    sorted_keys = keys[order]
    boundary = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    starts = np.concatenate(([0], np.flatnonzero(boundary) + 1))
    counts = np.diff(np.concatenate((starts, [n]))).astype(np.float64)

    def mean(values: NDArrayAny) -> NDArrayAny:
        v = values[order].astype(np.float64)
        sums = np.add.reduceat(v, starts, axis=0)
        return sums / (counts if v.ndim == 1 else counts[:, None])

    out: dict[str, NDArrayAny] = {"xyz_city": mean(xyz_city).astype(np.float32)}
    for name, values in columns.items():
        if values.shape[0] != n:
            raise InvalidArgument(name, f"has {values.shape[0]} rows, xyz_city has {n}")
        m = mean(values)
        if values.dtype == np.uint8:
            out[name] = np.clip(np.rint(m), 0, 255).astype(np.uint8)
        else:
            out[name] = m.astype(values.dtype)
    return out


def points_in_square(xyz_city: NDArrayF32, cx: float, cy: float, r: float) -> NDArrayBool:
    """Boolean mask of the L-infinity test (the definition the crop implements)."""
    x = xyz_city[:, 0].astype(np.float64)
    y = xyz_city[:, 1].astype(np.float64)
    mask: NDArrayBool = (np.abs(x - cx) <= r) & (np.abs(y - cy) <= r)
    return mask


__all__ = [
    "DEFAULT_EXCLUDE_WINDOW_S",
    "PATCH_COLUMNS",
    "Patch",
    "PatchLayer",
    "PatchPlan",
    "PatchQuery",
    "assemble_patch",
    "crop_rows",
    "is_excluded",
    "merge_voxels",
    "plan_patch",
    "points_in_square",
    "select_layers",
]
