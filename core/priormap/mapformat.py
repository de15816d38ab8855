"""The prior-map format: tile keys, point columns of a layer, layer and traversal metadata.

A map is a set of **layers**, one per (city, 50 m tile, traversal). A layer holds the voxelised points
a traversal left in one tile, in four columns:

=============  =========  =====  ==========================================================
column         dtype      width  meaning
=============  =========  =====  ==========================================================
xyz_city       float32    3      voxel-mean position in the city frame, metres
confidence     float16    1      reconstruction confidence in [0, 1]
rgb            uint8      3      mean colour
descriptor     float16    D      PCA-compressed semantic feature (D = 64; 0 for geometry-only)
=============  =========  =====  ==========================================================

Within a layer, points are stored in 5 m bands of y and sorted by x inside each band
(`priormap.row_bands`), so that a crop to a square is a few contiguous row ranges; the manifest entry
records where each band starts. Layers without band starts (written before bands) are sorted by x alone.
Every point of a layer lies in its tile: `floor(x / 50) == tx` and `floor(y / 50) == ty`,
computed in float64 from the stored float32 values.

A **merged layer** (written by compaction) stands for the layers of several traversals of one tile:
one row per 0.2 m voxel of the city frame, with the four columns above holding per-voxel means, and

===============  =========  =====  ========================================================
column           dtype      width  meaning
===============  =========  =====  ========================================================
traversal_count  uint32     1      traversals whose layer has a point in the voxel
merged_points    uint32     1      points of those layers in the voxel (the weight of the means)
first_seen_ns    int64      1      earliest start time of those traversals
last_seen_ns     int64      1      latest end time of those traversals
voxel            int32      3      the voxel, floor(xyz / 0.2) of its points in float64
acc_xyz_city     float64    3      the means at full precision, so that merging new layers into
acc_confidence   float32    1      a merged layer later rounds once, not once per merge
acc_rgb          float32    3
acc_descriptor   float32    D
===============  =========  =====  ========================================================

Its **compaction manifest** names the tile, the merged layer and the (traversal, layer) pairs it covers.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from priormap.errors import InvalidArgument
from priormap.row_bands import BANDS, stored_order
from priormap.typing import NDArrayAny, NDArrayF16, NDArrayF32, NDArrayU8

FORMAT_VERSION = "priormap-map/1"
TILE_SIZE_M = 50.0
VOXEL_SIZE_M = 0.2
DEFAULT_DESCRIPTOR_DIM = 64
MAX_LAYER_POINTS = 4_000_000  # a 50 m tile at 0.2 m holds 62,500 cells per height level
# City-frame coordinates beyond this are not a street map (AV2 city frames span a few tens of km).
MAX_ABS_COORD_M = 1.0e6

# Free-text metadata of a traversal (builder version, backends, PCA basis) is a label, not a document.
MAX_LABEL_CHARS = 256
# Matched with `fullmatch`: `$` in `re.match` also accepts a trailing newline.
_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_CITY_PATTERN = re.compile(r"[A-Z][A-Z0-9_]{1,15}")


def validate_id(value: str, field_name: str) -> str:
    """Identifiers become store keys: letters, digits, '.', '_' and '-', at most 128 characters."""
    if not isinstance(value, str) or not _ID_PATTERN.fullmatch(value):
        raise InvalidArgument(field_name, f"{value!r} is not a valid id (letters, digits, . _ -; <= 128)")
    return value


def validate_label(value: str, field_name: str) -> str:
    """Free-text metadata: at most MAX_LABEL_CHARS characters."""
    if len(value) > MAX_LABEL_CHARS:
        raise InvalidArgument(field_name, f"{len(value)} characters; at most {MAX_LABEL_CHARS}")
    return value


def validate_city(value: str, field_name: str = "city") -> str:
    """City codes are upper-case, as in AV2 (PIT, MIA, ...)."""
    if not isinstance(value, str) or not _CITY_PATTERN.fullmatch(value):
        raise InvalidArgument(field_name, f"{value!r} is not a city code (upper case, e.g. PIT)")
    return value


@dataclass(frozen=True, order=True)
class TileKey:
    """A 50 m x 50 m tile of a city frame."""

    city: str
    tx: int
    ty: int

    @classmethod
    def of_point(cls, city: str, x_m: float, y_m: float) -> TileKey:
        """The tile that holds city-frame point (x, y)."""
        return cls(city, math.floor(x_m / TILE_SIZE_M), math.floor(y_m / TILE_SIZE_M))

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max); a tile holds x_min <= x < x_max, y_min <= y < y_max."""
        x0, y0 = self.tx * TILE_SIZE_M, self.ty * TILE_SIZE_M
        return x0, y0, x0 + TILE_SIZE_M, y0 + TILE_SIZE_M

    def __str__(self) -> str:
        return f"{self.city}/{self.tx}/{self.ty}"


@dataclass(frozen=True)
class TileSpan:
    """The tiles tx0..tx1 x ty0..ty1 (inclusive) of one city."""

    city: str
    tx0: int
    tx1: int
    ty0: int
    ty1: int

    @property
    def count(self) -> int:
        """Tiles in the span."""
        return (self.tx1 - self.tx0 + 1) * (self.ty1 - self.ty0 + 1)

    def __contains__(self, key: object) -> bool:
        return (
            isinstance(key, TileKey)
            and key.city == self.city
            and self.tx0 <= key.tx <= self.tx1
            and self.ty0 <= key.ty <= self.ty1
        )

    def tiles(self) -> list[TileKey]:
        """Every tile of the span in TileKey order (costs `count`: bound the span first)."""
        return [
            TileKey(self.city, tx, ty)
            for tx in range(self.tx0, self.tx1 + 1)
            for ty in range(self.ty0, self.ty1 + 1)
        ]


def tile_span(city: str, cx_m: float, cy_m: float, range_m: float) -> TileSpan:
    """The tiles that can hold a point with max(|x - cx|, |y - cy|) <= range_m.

    The margin covers float64 rounding of the bounds (a few ulps), so the span grows with the
    range only, never with the size of the coordinates.
    """
    margin = 1e-9 * max(1.0, abs(cx_m), abs(cy_m), range_m)
    return TileSpan(
        city,
        math.floor((cx_m - range_m - margin) / TILE_SIZE_M),
        math.floor((cx_m + range_m + margin) / TILE_SIZE_M),
        math.floor((cy_m - range_m - margin) / TILE_SIZE_M),
        math.floor((cy_m + range_m + margin) / TILE_SIZE_M),
    )


def tiles_in_square(city: str, cx_m: float, cy_m: float, range_m: float) -> list[TileKey]:
    """Every tile that can hold a point with max(|x - cx|, |y - cy|) <= range_m."""
    return tile_span(city, cx_m, cy_m, range_m).tiles()


def column_specs(descriptor_dim: int) -> dict[str, tuple[np.dtype[np.generic], int]]:
    """Stored columns of a layer: name -> (dtype, width)."""
    return {
        "xyz_city": (np.dtype(np.float32), 3),
        "confidence": (np.dtype(np.float16), 1),
        "rgb": (np.dtype(np.uint8), 3),
        "descriptor": (np.dtype(np.float16), descriptor_dim),
    }


STORED_COLUMNS = ("xyz_city", "confidence", "rgb", "descriptor")
# Columns only a merged layer stores: what retrieval may return beside the four above ...
VOXEL_COLUMNS = ("traversal_count", "merged_points", "first_seen_ns", "last_seen_ns")
# ... and what only compaction reads (the merge state at full precision).
ACCUMULATOR_COLUMNS = ("voxel", "acc_xyz_city", "acc_confidence", "acc_rgb", "acc_descriptor")
MERGED_COLUMNS = STORED_COLUMNS + VOXEL_COLUMNS + ACCUMULATOR_COLUMNS
# Columns stored as (N,) arrays; every other column is (N, width).
FLAT_COLUMNS = frozenset({"confidence", "acc_confidence", *VOXEL_COLUMNS})


def merged_column_specs(descriptor_dim: int) -> dict[str, tuple[np.dtype[np.generic], int]]:
    """Stored columns of a merged layer: name -> (dtype, width); a superset of `column_specs`."""
    specs = column_specs(descriptor_dim)
    specs.update(
        {
            "traversal_count": (np.dtype(np.uint32), 1),
            "merged_points": (np.dtype(np.uint32), 1),
            "first_seen_ns": (np.dtype(np.int64), 1),
            "last_seen_ns": (np.dtype(np.int64), 1),
            "voxel": (np.dtype(np.int32), 3),
            "acc_xyz_city": (np.dtype(np.float64), 3),
            "acc_confidence": (np.dtype(np.float32), 1),
            "acc_rgb": (np.dtype(np.float32), 3),
            "acc_descriptor": (np.dtype(np.float32), descriptor_dim),
        }
    )
    return specs


def parse_bands(raw: object, point_count: int) -> tuple[int, ...]:
    """Band starts of a manifest entry: absent, or 11 non-decreasing rows from 0 to `point_count`."""
    if raw is None:
        return ()
    if not isinstance(raw, list) or len(raw) != BANDS + 1:
        raise InvalidArgument("bands", f"want {BANDS + 1} band starts, got {raw!r}")
    bands = tuple(int(v) for v in raw)
    if bands[0] != 0 or bands[-1] != point_count or any(b < a for a, b in itertools.pairwise(bands)):
        raise InvalidArgument("bands", f"{bands} are not rising row starts of {point_count} rows")
    return bands


def column_shape(name: str, point_count: int, width: int) -> tuple[int, ...]:
    """The array shape of a stored column with `point_count` rows."""
    return (point_count,) if name in FLAT_COLUMNS else (point_count, width)


@dataclass(frozen=True, eq=False)
class LayerPoints:
    """The points of one layer, validated (`in_stored_order` puts them in the stored order).

    Notation: N points, D descriptor width.

    Attributes:
        xyz_city: (N, 3) float32, city frame, metres.
        confidence: (N,) float16 in [0, 1].
        rgb: (N, 3) uint8.
        descriptor: (N, D) float16; D may be 0.
    """

    xyz_city: NDArrayF32
    confidence: NDArrayF16
    rgb: NDArrayU8
    descriptor: NDArrayF16

    def __post_init__(self) -> None:
        n = _check_array("xyz_city", self.xyz_city, np.float32, 2, 3)
        _check_array("confidence", self.confidence, np.float16, 1, None, n)
        _check_array("rgb", self.rgb, np.uint8, 2, 3, n)
        _check_array("descriptor", self.descriptor, np.float16, 2, None, n)
        if n == 0:
            raise InvalidArgument("point_count", "a layer needs at least one point")
        if n > MAX_LAYER_POINTS:
            raise InvalidArgument(
                "point_count", f"{n} points exceed the limit of {MAX_LAYER_POINTS} per layer"
            )
        for name in ("xyz_city", "confidence", "descriptor"):
            values = getattr(self, name)
            if not np.all(np.isfinite(values)):
                bad = int(np.count_nonzero(~np.isfinite(values)))
                raise InvalidArgument(name, f"{bad} NaN or infinite values")
        if np.any(np.abs(self.xyz_city) > MAX_ABS_COORD_M):
            raise InvalidArgument("xyz_city", f"coordinates beyond +-{MAX_ABS_COORD_M:g} m")
        conf = self.confidence
        if np.any((conf < 0) | (conf > 1)):
            raise InvalidArgument("confidence", "values outside [0, 1]")

    @property
    def point_count(self) -> int:
        """N."""
        return int(self.xyz_city.shape[0])

    @property
    def descriptor_dim(self) -> int:
        """D."""
        return int(self.descriptor.shape[1])

    @classmethod
    def from_columns(cls, columns: Mapping[str, NDArrayAny]) -> LayerPoints:
        """Build from a mapping with the four stored column names; missing columns are an error."""
        missing = [c for c in STORED_COLUMNS if c not in columns]
        if missing:
            raise InvalidArgument(missing[0], "column is missing")
        confidence = columns["confidence"]
        if confidence.ndim == 2 and confidence.shape[1:] == (1,):
            confidence = confidence[:, 0]
        return cls(columns["xyz_city"], confidence, columns["rgb"], columns["descriptor"])

    def columns(self) -> dict[str, NDArrayAny]:
        """Name -> array, in the stored layout."""
        return {
            "xyz_city": self.xyz_city,
            "confidence": self.confidence,
            "rgb": self.rgb,
            "descriptor": self.descriptor,
        }

    def check_in_tile(self, tile: TileKey) -> None:
        """Raise unless every point lies in `tile` (floor of float64 coordinates / 50 m)."""
        x = self.xyz_city[:, 0].astype(np.float64)
        y = self.xyz_city[:, 1].astype(np.float64)
        outside = (np.floor(x / TILE_SIZE_M) != tile.tx) | (np.floor(y / TILE_SIZE_M) != tile.ty)
        if np.any(outside):
            raise InvalidArgument(
                "xyz_city", f"{int(np.count_nonzero(outside))} points lie outside tile ({tile.tx}, {tile.ty})"
            )

    def in_stored_order(self, tile: TileKey) -> LayerPoints:
        """The same points in the stored order of a layer of `tile`: by 5 m band of y, then by x."""
        order = stored_order(self.xyz_city, tile.ty)
        if np.all(order[1:] > order[:-1]):
            return self
        return LayerPoints(
            np.ascontiguousarray(self.xyz_city[order]),
            np.ascontiguousarray(self.confidence[order]),
            np.ascontiguousarray(self.rgb[order]),
            np.ascontiguousarray(self.descriptor[order]),
        )

    def bbox(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the stored float32 values, as Python floats (exact)."""
        xy = self.xyz_city[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _check_array(
    name: str,
    array: object,
    dtype: type[np.generic],
    ndim: int,
    width: int | None,
    length: int | None = None,
) -> int:
    if not isinstance(array, np.ndarray):
        raise InvalidArgument(name, f"expected a numpy array, got {type(array).__name__}")
    if array.dtype != np.dtype(dtype):
        raise InvalidArgument(name, f"expected dtype {np.dtype(dtype).name}, got {array.dtype.name}")
    if array.ndim != ndim:
        raise InvalidArgument(name, f"expected {ndim} dimensions, got shape {array.shape}")
    if width is not None and array.shape[1] != width:
        raise InvalidArgument(name, f"expected shape (N, {width}), got {array.shape}")
    if length is not None and array.shape[0] != length:
        raise InvalidArgument(name, f"has {array.shape[0]} rows, xyz_city has {length}")
    return int(array.shape[0])


@dataclass(frozen=True)
class TraversalMeta:
    """What a writer declares about a traversal (one drive through an area)."""

    traversal_id: str
    log_id: str
    city: str
    start_time_ns: int
    end_time_ns: int
    builder_version: str = ""
    feature_backend: str = "none"
    pca_basis_version: str = ""
    descriptor_dim: int = DEFAULT_DESCRIPTOR_DIM
    reconstruction_backend: str = ""

    def __post_init__(self) -> None:
        validate_id(self.traversal_id, "traversal_id")
        validate_id(self.log_id, "log_id")
        validate_city(self.city)
        if self.start_time_ns < 0 or self.end_time_ns < self.start_time_ns:
            raise InvalidArgument(
                "end_time_ns", f"time span [{self.start_time_ns}, {self.end_time_ns}] is not a valid interval"
            )
        if not 0 <= self.descriptor_dim <= 1024:
            raise InvalidArgument("descriptor_dim", f"{self.descriptor_dim} is outside [0, 1024]")


@dataclass(frozen=True)
class LayerRecord:
    """A committed layer as the catalog knows it (no point data).

    A merged layer has no traversal of its own: `traversal_id` and `log_id` are empty, `covers`
    names the traversals it merges and the time span is theirs.
    """

    layer_id: str
    traversal_id: str
    log_id: str
    tile: TileKey
    point_count: int
    start_time_ns: int
    end_time_ns: int
    bbox: tuple[float, float, float, float]  # (x_min, y_min, x_max, y_max) of the stored points
    descriptor_dim: int
    covers: tuple[str, ...] = ()  # a merged layer: the traversals it stands for, sorted
    bands: tuple[int, ...] = ()  # row start of each 5 m band of y and the end; () sorted by x alone

    @property
    def is_merged(self) -> bool:
        """Whether this is a merged layer (written by compaction)."""
        return bool(self.covers)

    def to_json(self) -> dict[str, object]:
        """Manifest entry (traversal fields live in the traversal manifest)."""
        entry: dict[str, object] = {
            "layer_id": self.layer_id,
            "tx": self.tile.tx,
            "ty": self.tile.ty,
            "point_count": self.point_count,
            "bbox": list(self.bbox),
        }
        if self.bands:
            entry["bands"] = list(self.bands)
        return entry


@dataclass(frozen=True)
class TraversalManifest:
    """The commit record of a traversal: once stored, its layers are visible, all at once."""

    meta: TraversalMeta
    layers: tuple[LayerRecord, ...]
    committed_time_ns: int
    version: str
    status: str = "committed"
    tiles: tuple[TileKey, ...] = field(default=())

    @property
    def point_count(self) -> int:
        """Points over all layers."""
        return sum(layer.point_count for layer in self.layers)

    def to_json(self) -> dict[str, object]:
        """The JSON stored as the traversal's catalog entry."""
        m = self.meta
        return {
            "format": FORMAT_VERSION,
            "traversal_id": m.traversal_id,
            "log_id": m.log_id,
            "city": m.city,
            "start_time_ns": m.start_time_ns,
            "end_time_ns": m.end_time_ns,
            "builder_version": m.builder_version,
            "feature_backend": m.feature_backend,
            "pca_basis_version": m.pca_basis_version,
            "descriptor_dim": m.descriptor_dim,
            "reconstruction_backend": m.reconstruction_backend,
            "status": self.status,
            "committed_time_ns": self.committed_time_ns,
            "version": self.version,
            "layers": [layer.to_json() for layer in self.layers],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, object]) -> TraversalManifest:
        """Parse a stored catalog entry."""
        meta = TraversalMeta(
            traversal_id=str(data["traversal_id"]),
            log_id=str(data["log_id"]),
            city=str(data["city"]),
            start_time_ns=int(str(data["start_time_ns"])),
            end_time_ns=int(str(data["end_time_ns"])),
            builder_version=str(data.get("builder_version", "")),
            feature_backend=str(data.get("feature_backend", "none")),
            pca_basis_version=str(data.get("pca_basis_version", "")),
            descriptor_dim=int(str(data.get("descriptor_dim", DEFAULT_DESCRIPTOR_DIM))),
            reconstruction_backend=str(data.get("reconstruction_backend", "")),
        )
        raw_layers = data["layers"]
        assert isinstance(raw_layers, list)
        layers = []
        for entry in raw_layers:
            tile = TileKey(meta.city, int(entry["tx"]), int(entry["ty"]))
            bbox = tuple(float(v) for v in entry["bbox"])
            layers.append(
                LayerRecord(
                    layer_id=str(entry["layer_id"]),
                    traversal_id=meta.traversal_id,
                    log_id=meta.log_id,
                    tile=tile,
                    point_count=int(entry["point_count"]),
                    start_time_ns=meta.start_time_ns,
                    end_time_ns=meta.end_time_ns,
                    bbox=(bbox[0], bbox[1], bbox[2], bbox[3]),
                    descriptor_dim=meta.descriptor_dim,
                    bands=parse_bands(entry.get("bands"), int(entry["point_count"])),
                )
            )
        return cls(
            meta=meta,
            layers=tuple(layers),
            committed_time_ns=int(str(data["committed_time_ns"])),
            version=str(data["version"]),
            status=str(data.get("status", "committed")),
            tiles=tuple(sorted({layer.tile for layer in layers})),
        )


COMPACTION_FORMAT = "priormap-merged/1"


@dataclass(frozen=True)
class CompactionManifest:
    """The commit record of a tile's merged layer (once stored, retrieval may read that layer).

    Retrieval reads it instead of the per-traversal layers it covers, where a query allows.

    Attributes:
        tile: the tile.
        layer_id: the merged layer.
        point_count: its rows (voxels).
        bbox: (x_min, y_min, x_max, y_max) of its stored points.
        covers: the (traversal_id, layer_id) pairs it merges, sorted; it stands for the tile only while
            each of these layers is the traversal's current layer of the tile.
        voxel_size_m: edge of its voxels.
        committed_time_ns: when it was written.
        version: a fresh id per compaction.
        bands: its band starts (`LayerRecord.bands`); () for one sorted by x alone.
    """

    tile: TileKey
    layer_id: str
    point_count: int
    bbox: tuple[float, float, float, float]
    covers: tuple[tuple[str, str], ...]
    voxel_size_m: float
    committed_time_ns: int
    version: str
    bands: tuple[int, ...] = ()

    @property
    def covered_traversal_ids(self) -> tuple[str, ...]:
        """The traversals the merged layer stands for, sorted."""
        return tuple(sorted(t for t, _ in self.covers))

    @property
    def covered_layer_ids(self) -> frozenset[str]:
        """The per-traversal layers the merged layer stands for."""
        return frozenset(lid for _, lid in self.covers)

    def to_json(self) -> dict[str, object]:
        """The JSON stored as the tile's compaction entry."""
        return {
            "format": COMPACTION_FORMAT,
            "city": self.tile.city,
            "tx": self.tile.tx,
            "ty": self.tile.ty,
            "layer_id": self.layer_id,
            "point_count": self.point_count,
            "bbox": list(self.bbox),
            "covers": [{"traversal_id": t, "layer_id": lid} for t, lid in self.covers],
            "voxel_size_m": self.voxel_size_m,
            "committed_time_ns": self.committed_time_ns,
            "version": self.version,
            **({"bands": list(self.bands)} if self.bands else {}),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, object]) -> CompactionManifest:
        """Parse a stored compaction entry.

        Raises:
            InvalidArgument: the entry is not a compaction manifest of this format.
        """
        if data.get("format") != COMPACTION_FORMAT:
            raise InvalidArgument("format", f"{data.get('format')!r} is not {COMPACTION_FORMAT}")
        try:
            raw_covers = data["covers"]
            raw_bbox = data["bbox"]
            if not isinstance(raw_covers, list) or not isinstance(raw_bbox, list) or len(raw_bbox) != 4:
                raise TypeError("covers and bbox must be lists")
            bbox = tuple(float(v) for v in raw_bbox)
            return cls(
                tile=TileKey(validate_city(str(data["city"])), int(str(data["tx"])), int(str(data["ty"]))),
                layer_id=validate_id(str(data["layer_id"]), "layer_id"),
                point_count=int(str(data["point_count"])),
                bbox=(bbox[0], bbox[1], bbox[2], bbox[3]),
                covers=tuple(sorted((str(c["traversal_id"]), str(c["layer_id"])) for c in raw_covers)),
                voxel_size_m=float(str(data["voxel_size_m"])),
                committed_time_ns=int(str(data["committed_time_ns"])),
                version=str(data["version"]),
                bands=parse_bands(data.get("bands"), int(str(data["point_count"]))),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidArgument("compaction", f"malformed manifest ({exc})") from exc
