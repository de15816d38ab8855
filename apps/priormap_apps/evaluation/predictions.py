"""The predictions directory `P/`: the contract between producers (model, replay client) and `priormap eval`.

Layout (format `priormap-predictions/1`)::

    P/
      meta.json            required; written last, so a directory without it is incomplete
      detections.feather   optional; one row per 3D box
      map.feather          optional (or map.parquet, not both); one row per predicted map polyline

At least one of the two tables must be present. Every row belongs to a *sample*: one LiDAR sweep of a
log, keyed by `(log_id, timestamp_ns)` where `timestamp_ns` is the sweep's LiDAR timestamp (the AV2
sample key). All geometry is in the **ego frame at that timestamp** (AV2: x forward, y left, z up),
metres and radians.

`detections.feather` columns (the columns the official `av2` detection evaluator reads, plus the keys):

    =============  ========  ==========================================================
    log_id         string    AV2 log id
    timestamp_ns   int64     LiDAR sweep timestamp of the sample
    category       string    an AV2 annotation category (`AnnotationCategories`, upper case)
    score          float     confidence; higher is better (ranks the detections)
    tx_m ty_m tz_m float     box centre, ego frame, m
    length_m       float     extent along the box's own x (heading) axis, m, > 0
    width_m        float     extent along the box's y axis, m, > 0
    height_m       float     extent along z, m, > 0
    qw qx qy qz    float     unit quaternion (scalar first) of `ego_R_box`
    =============  ========  ==========================================================

    Optional, carried but not evaluated: `vx_mps`, `vy_mps` (ego-frame velocity), `track_uuid`.
    Other columns are rejected so that a misspelt column is not silently ignored.

`map.feather` / `map.parquet` columns:

    =============  =============  ===========================================================
    log_id         string         AV2 log id
    timestamp_ns   int64          LiDAR sweep timestamp of the sample
    label          string         one of `MAP_CLASSES`: "ped_crossing", "divider", "boundary"
    score          float          confidence of the element
    points_m       list<float>    K >= 2 ego-frame (x, y) vertices, flattened row-major
                                  [x0, y0, x1, y1, ...] (2K values; K = 20 for the model), or
                                  list<list<float>> of K [x, y] pairs; K may vary by row
    =============  =============  ===========================================================

    A flat `points_m` row does not say how many coordinates a point has, so the field carries it as
    metadata `coords_dim` = "2" (`write_predictions` writes it). Without that metadata a row of 6n
    values, which could as well be 2n (x, y, z) points, is refused as ambiguous; a flattened (x, y, z)
    polyline always has an odd or an ambiguous length, so it is never read as (x, y) points.

`meta.json`: ``{"format": "priormap-predictions/1", "model": str, "prior": str, "config": {...},
"split": str, "samples": [{"log_id": str, "timestamp_ns": int}, ...] | null, "notes": str}``.
`model` names the checkpoint or method; `prior` names the prior used ("none" for a run without one,
else e.g. the store, feature backend and its version); `config` is free-form JSON of the run. `samples`
lists every sample the producer ran on, including samples where it predicted nothing; it is the
evaluated set (when null, the set is the samples that appear in the tables). Every table row must
belong to a listed sample.

Errors in any file raise `priormap.errors.InvalidArgument` whose field is `<file>:<column>`.

Notation:
    M: number of detections (rows of `detections.feather`).
    E: number of map elements (rows of the map table).
    K: number of vertices of one map element.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.feather as pa_feather
import pyarrow.parquet as pa_parquet

from priormap.data.samples import MAP_CLASSES, Boxes3D
from priormap.errors import InvalidArgument, NotFound
from priormap.geometry import yaw_to_quaternions
from priormap.typing import NDArrayF64, NDArrayI64

FORMAT: Final = "priormap-predictions/1"
META_FILE: Final = "meta.json"
DETECTIONS_FILE: Final = "detections.feather"
MAP_FILES: Final = ("map.feather", "map.parquet")

KEY_COLUMNS: Final = ("log_id", "timestamp_ns")
CUBOID_COLUMNS: Final = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
DETECTION_COLUMNS: Final = (*KEY_COLUMNS, "category", "score", *CUBOID_COLUMNS)
OPTIONAL_DETECTION_COLUMNS: Final = ("vx_mps", "vy_mps", "track_uuid")
MAP_COLUMNS: Final = (*KEY_COLUMNS, "label", "score", "points_m")
COORDS_DIM_KEY: Final = b"coords_dim"
"""Field metadata of a flat `points_m` column: coordinates per point (always b"2" here)."""

ANNOTATION_CATEGORIES: Final = frozenset(
    {
        "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
        "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
        "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
        "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN",
        "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR",
        "WHEELED_DEVICE", "WHEELED_RIDER",
    }
)  # fmt: skip
"""av2's `AnnotationCategories` (30 names; the detection benchmark evaluates 26 of them)."""

QUATERNION_TOLERANCE: Final = 1e-3

SampleId = tuple[str, int]
"""(log_id, timestamp_ns) of one sample."""


@dataclass(frozen=True)
class PredictionMeta:
    """The run description stored in `meta.json`.

    Attributes:
        model: checkpoint or method name.
        prior: the prior map used; "none" for a run without one.
        config: free-form JSON-serialisable run configuration.
        split: dataset split the predictions are for ("" when unknown).
        samples: every sample the producer ran on (the evaluated set), or None for "the samples that
            appear in the tables".
        notes: free text.
    """

    model: str
    prior: str
    config: Mapping[str, Any] = field(default_factory=dict)
    split: str = ""
    samples: tuple[SampleId, ...] | None = None
    notes: str = ""

    def __post_init__(self) -> None:
        if not self.model:
            raise InvalidArgument("meta.model", "must be a non-empty string")
        if not self.prior:
            raise InvalidArgument("meta.prior", 'must be a non-empty string ("none" without a prior)')
        if self.samples is not None and len(set(self.samples)) != len(self.samples):
            raise InvalidArgument("meta.samples", "lists a sample twice")
        try:
            json.dumps(dict(self.config))
        except (TypeError, ValueError) as exc:
            raise InvalidArgument("meta.config", f"is not JSON-serialisable: {exc}") from exc

    def to_json(self) -> dict[str, Any]:
        """The `meta.json` object."""
        return {
            "format": FORMAT,
            "model": self.model,
            "prior": self.prior,
            "config": dict(self.config),
            "split": self.split,
            "samples": (
                None
                if self.samples is None
                else [{"log_id": log, "timestamp_ns": int(ts)} for log, ts in self.samples]
            ),
            "notes": self.notes,
        }

    @classmethod
    def from_json(cls, data: object, source: str) -> PredictionMeta:
        """Parse and validate a `meta.json` object (`source` names the file in errors)."""
        if not isinstance(data, dict):
            raise InvalidArgument(source, "must hold a JSON object")
        if data.get("format") != FORMAT:
            raise InvalidArgument(f"{source}:format", f"expected {FORMAT!r}, got {data.get('format')!r}")
        for key in ("model", "prior"):
            if not isinstance(data.get(key), str) or not data[key]:
                raise InvalidArgument(f"{source}:{key}", "must be a non-empty string")
        config = data.get("config", {})
        if not isinstance(config, dict):
            raise InvalidArgument(f"{source}:config", "must be a JSON object")
        samples: tuple[SampleId, ...] | None = None
        raw = data.get("samples")
        if raw is not None:
            if not isinstance(raw, list):
                raise InvalidArgument(f"{source}:samples", "must be a list or null")
            parsed = []
            for i, item in enumerate(raw):
                if (
                    not isinstance(item, dict)
                    or not isinstance(item.get("log_id"), str)
                    or not isinstance(item.get("timestamp_ns"), int)
                    or isinstance(item.get("timestamp_ns"), bool)
                ):
                    raise InvalidArgument(
                        f"{source}:samples", f"item {i} must be {{'log_id': str, 'timestamp_ns': int}}"
                    )
                parsed.append((item["log_id"], int(item["timestamp_ns"])))
            samples = tuple(parsed)
        try:
            return cls(
                model=data["model"],
                prior=data["prior"],
                config=config,
                split=str(data.get("split", "")),
                samples=samples,
                notes=str(data.get("notes", "")),
            )
        except InvalidArgument as exc:
            raise InvalidArgument(f"{source}:{exc.field.removeprefix('meta.')}", exc.message) from exc


@dataclass(frozen=True)
class MapPredictions:
    """Predicted map elements, one entry per row of the map table.

    Attributes:
        log_id: (E,) log id of each element's sample.
        timestamp_ns: (E,) int64 sample timestamps.
        label: (E,) int64 index into `MAP_CLASSES`.
        score: (E,) float64 confidences.
        points_m: E arrays of shape (K, 2), float64, ego-frame (x, y) vertices.
    """

    log_id: tuple[str, ...]
    timestamp_ns: NDArrayI64
    label: NDArrayI64
    score: NDArrayF64
    points_m: tuple[NDArrayF64, ...]

    def __post_init__(self) -> None:
        n = len(self.log_id)
        for name in ("timestamp_ns", "label", "score", "points_m"):
            if len(getattr(self, name)) != n:
                raise InvalidArgument(name, f"has {len(getattr(self, name))} entries, log_id has {n}")

    def __len__(self) -> int:
        return len(self.log_id)

    @classmethod
    def empty(cls) -> MapPredictions:
        """No elements."""
        return cls((), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), ())

    def sample_ids(self) -> set[SampleId]:
        """The samples that have at least one element."""
        return {(log, int(ts)) for log, ts in zip(self.log_id, self.timestamp_ns, strict=True)}

    def group_by_sample(self) -> dict[SampleId, NDArrayI64]:
        """Element indices of each sample, in table order."""
        groups: dict[SampleId, list[int]] = {}
        for i, (log, ts) in enumerate(zip(self.log_id, self.timestamp_ns, strict=True)):
            groups.setdefault((log, int(ts)), []).append(i)
        return {key: np.asarray(rows, dtype=np.int64) for key, rows in groups.items()}

    def to_table(self) -> pa.Table:
        """The arrow table as stored: `points_m` flattened to 2K float64 values per row, marked 2-D."""
        flat = [np.asarray(p, dtype=np.float64).reshape(-1) for p in self.points_m]
        points_field = pa.field("points_m", pa.list_(pa.float64()), metadata={COORDS_DIM_KEY: b"2"})
        schema = pa.schema(
            [
                pa.field("log_id", pa.string()),
                pa.field("timestamp_ns", pa.int64()),
                pa.field("label", pa.string()),
                pa.field("score", pa.float64()),
                points_field,
            ]
        )
        columns = {
            "log_id": list(self.log_id),
            "timestamp_ns": self.timestamp_ns,
            "label": [MAP_CLASSES[int(i)] for i in self.label],
            "score": self.score,
            "points_m": [f.tolist() for f in flat],
        }
        return pa.table(columns, schema=schema)


@dataclass(frozen=True)
class Predictions:
    """A validated predictions directory.

    Attributes:
        directory: where it was read from.
        meta: the run description.
        detections: (M, 14+) validated detections table (None when the directory has none), with
            `log_id` and `category` as Python strings and `timestamp_ns` int64.
        map_elements: the map predictions (None when the directory has none).
    """

    directory: Path
    meta: PredictionMeta
    detections: pd.DataFrame | None
    map_elements: MapPredictions | None

    def table_sample_ids(self) -> set[SampleId]:
        """The samples that appear in either table."""
        ids: set[SampleId] = set()
        if self.detections is not None:
            ids |= _detection_sample_ids(self.detections)
        if self.map_elements is not None:
            ids |= self.map_elements.sample_ids()
        return ids

    def sample_ids(self) -> tuple[SampleId, ...]:
        """The evaluated samples: `meta.samples` when listed, else those in the tables; sorted."""
        if self.meta.samples is not None:
            return tuple(sorted(self.meta.samples))
        return tuple(sorted(self.table_sample_ids()))


# ------------------------------------------------------------------------------------------ helpers


def _detection_sample_ids(frame: pd.DataFrame) -> set[SampleId]:
    return {(str(log), int(ts)) for log, ts in zip(frame["log_id"], frame["timestamp_ns"], strict=True)}


def detections_frame(
    log_id: str,
    timestamp_ns: int,
    center_m: NDArrayF64,
    size_lwh_m: NDArrayF64,
    yaw_rad: NDArrayF64,
    category: Sequence[str],
    score: NDArrayF64,
    velocity_mps: NDArrayF64 | None = None,
) -> pd.DataFrame:
    """The detection rows of one sample as a `detections.feather` frame (not yet validated).

    Args:
        log_id: the sample's log.
        timestamp_ns: the sample's LiDAR timestamp.
        center_m: (M, 3) box centres, ego frame.
        size_lwh_m: (M, 3) length, width, height.
        yaw_rad: (M,) headings about +z.
        category: M AV2 category names.
        score: (M,) confidences.
        velocity_mps: optional (M, 2) or (M, 3) ego-frame velocities (only x, y are stored).
    """
    center = np.asarray(center_m, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size_lwh_m, dtype=np.float64).reshape(-1, 3)
    quat = yaw_to_quaternions(np.asarray(yaw_rad, dtype=np.float64).reshape(-1))
    n = len(center)
    frame = pd.DataFrame(
        {
            "log_id": pd.Series([log_id] * n, dtype=object),
            "timestamp_ns": np.full(n, int(timestamp_ns), dtype=np.int64),
            "category": pd.Series([str(c) for c in category], dtype=object),
            "score": np.asarray(score, dtype=np.float64).reshape(-1),
            "tx_m": center[:, 0],
            "ty_m": center[:, 1],
            "tz_m": center[:, 2],
            "length_m": size[:, 0],
            "width_m": size[:, 1],
            "height_m": size[:, 2],
            "qw": quat[:, 0],
            "qx": quat[:, 1],
            "qy": quat[:, 2],
            "qz": quat[:, 3],
        }
    )
    if velocity_mps is not None:
        velocity = np.asarray(velocity_mps, dtype=np.float64).reshape(n, -1) if n else np.zeros((0, 2))
        frame["vx_mps"] = velocity[:, 0]
        frame["vy_mps"] = velocity[:, 1]
    return frame


def boxes_frame(
    log_id: str, timestamp_ns: int, boxes: Boxes3D, score: NDArrayF64 | None = None
) -> pd.DataFrame:
    """`detections_frame` of a `Boxes3D` (score 1 for every box when `score` is None)."""
    scores = np.ones(len(boxes)) if score is None else np.asarray(score, dtype=np.float64)
    return detections_frame(
        log_id,
        timestamp_ns,
        boxes.center_m,
        boxes.size_lwh_m,
        boxes.yaw_rad,
        boxes.category,
        scores,
        boxes.velocity_mps[:, :2],
    )


# ------------------------------------------------------------------------------------------ validation


def _string_column(values: pd.Series, field_name: str) -> pd.Series:
    as_object = values.astype(object)
    bad = [v for v in as_object if not isinstance(v, str) or not v]
    if bad:
        raise InvalidArgument(field_name, f"must hold non-empty strings, found {bad[0]!r}")
    return as_object


def _integer_column(values: pd.Series, field_name: str) -> NDArrayI64:
    if not pd.api.types.is_integer_dtype(values.dtype) or pd.api.types.is_bool_dtype(values.dtype):
        raise InvalidArgument(field_name, f"must be an integer column, got dtype {values.dtype}")
    if values.isna().any():
        raise InvalidArgument(field_name, "contains nulls")
    out: NDArrayI64 = values.to_numpy(dtype=np.int64)
    if np.any(out < 0):
        raise InvalidArgument(field_name, "contains negative timestamps")
    return out


def _float_column(values: pd.Series, field_name: str) -> NDArrayF64:
    if not pd.api.types.is_numeric_dtype(values.dtype) or pd.api.types.is_bool_dtype(values.dtype):
        raise InvalidArgument(field_name, f"must be a numeric column, got dtype {values.dtype}")
    out: NDArrayF64 = values.to_numpy(dtype=np.float64, na_value=np.nan)
    if not np.all(np.isfinite(out)):
        raise InvalidArgument(
            field_name, f"contains NaN or infinite values (row {int(np.argmin(np.isfinite(out)))})"
        )
    return out


def validate_detections(frame: pd.DataFrame, source: str) -> pd.DataFrame:
    """Check a detections table against the contract and return it with canonical dtypes.

    Args:
        frame: the table as read.
        source: the file name used in error fields (`<source>:<column>`).

    Returns:
        A new frame: the required columns first (float64 geometry, int64 timestamps, object strings),
        then the optional ones present.

    Raises:
        InvalidArgument: a column is missing, unknown, of the wrong type or holds an invalid value.
    """
    missing = [c for c in DETECTION_COLUMNS if c not in frame.columns]
    if missing:
        raise InvalidArgument(
            f"{source}:{missing[0]}", f"missing column (required: {list(DETECTION_COLUMNS)})"
        )
    unknown = [c for c in frame.columns if c not in DETECTION_COLUMNS and c not in OPTIONAL_DETECTION_COLUMNS]
    if unknown:
        raise InvalidArgument(f"{source}:{unknown[0]}", "unknown column")
    out = pd.DataFrame(index=pd.RangeIndex(len(frame)))
    out["log_id"] = _string_column(frame["log_id"], f"{source}:log_id").to_numpy()
    out["timestamp_ns"] = _integer_column(frame["timestamp_ns"], f"{source}:timestamp_ns")
    category = _string_column(frame["category"], f"{source}:category")
    unknown_categories = sorted(set(category) - ANNOTATION_CATEGORIES)
    if unknown_categories:
        raise InvalidArgument(
            f"{source}:category", f"unknown AV2 categories {unknown_categories[:3]} (names are upper case)"
        )
    out["category"] = category.to_numpy()
    for column in ("score", *CUBOID_COLUMNS):
        out[column] = _float_column(frame[column], f"{source}:{column}")
    for column in ("length_m", "width_m", "height_m"):
        if np.any(out[column].to_numpy() <= 0):
            raise InvalidArgument(f"{source}:{column}", "box sizes must be positive")
    quat = out.loc[:, ["qw", "qx", "qy", "qz"]].to_numpy()
    norms = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_TOLERANCE)
    if len(bad):
        raise InvalidArgument(
            f"{source}:qw", f"row {int(bad[0])} is not a unit quaternion (norm {norms[bad[0]]:.4f})"
        )
    for column in ("vx_mps", "vy_mps"):
        if column in frame.columns:
            out[column] = _float_column(frame[column], f"{source}:{column}")
    if "track_uuid" in frame.columns:
        out["track_uuid"] = frame["track_uuid"].astype(object).to_numpy()
    return out


def _is_list_type(kind: pa.DataType) -> bool:
    return bool(pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind))


def _declared_coords_dim(points_field: pa.Field, field_name: str) -> int | None:
    """The `coords_dim` metadata of the `points_m` field (None when absent); only 2 is accepted."""
    declared = (points_field.metadata or {}).get(COORDS_DIM_KEY)
    if declared is None:
        return None
    if declared != b"2":
        raise InvalidArgument(
            field_name,
            f"field metadata coords_dim={declared.decode(errors='replace')!r}: the map table takes "
            "ego-frame (x, y) points only",
        )
    return 2


def _nested_points(array: pa.Array, field_name: str) -> tuple[NDArrayF64, ...]:
    """Rows of K [x, y] pairs as (K, 2) arrays."""
    points = []
    for row, value in enumerate(array.to_pylist()):
        try:
            xy = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidArgument(field_name, f"row {row}: {exc}") from exc
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise InvalidArgument(
                field_name, f"row {row}: expected K [x, y] pairs (2-D points), got shape {xy.shape}"
            )
        points.append(xy)
    return tuple(points)


def _check_flat_lengths(lengths: NDArrayI64, declared_dim: int | None, field_name: str) -> None:
    """Refuse a flat row that is not 2K values, or (without `declared_dim`) could be (x, y, z) points."""
    odd = np.flatnonzero(lengths % 2)
    if len(odd):
        row = int(odd[0])
        raise InvalidArgument(
            field_name,
            f"row {row}: an odd number of values ({int(lengths[row])}), expected 2K (x, y) values; "
            "(x, y, z) points are not accepted",
        )
    ambiguous = np.flatnonzero((lengths % 6 == 0) & (lengths > 0))
    if declared_dim is None and len(ambiguous):
        row, n = int(ambiguous[0]), int(lengths[ambiguous[0]])
        raise InvalidArgument(
            field_name,
            f"row {row}: {n} values are {n // 2} (x, y) or {n // 3} (x, y, z) points; store K [x, y] "
            f"pairs (list<list<float>>) or give the field the metadata {COORDS_DIM_KEY.decode()}=2",
        )


def _flat_points(array: pa.Array, declared_dim: int | None, field_name: str) -> tuple[NDArrayF64, ...]:
    """Rows of 2K flat values as (K, 2) arrays."""
    kind = array.type
    if not (pa.types.is_floating(kind.value_type) or pa.types.is_integer(kind.value_type)):
        raise InvalidArgument(field_name, f"must hold numbers, got {kind.value_type}")
    values = np.asarray(array.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    if pa.types.is_fixed_size_list(kind):
        offsets = np.arange(len(array) + 1, dtype=np.int64) * kind.list_size
    else:
        offsets = np.asarray(array.offsets.to_numpy(), dtype=np.int64)
        offsets = offsets - offsets[0]
    _check_flat_lengths(np.diff(offsets), declared_dim, field_name)
    # np.split of zero rows would still give one (empty) piece.
    return tuple(np.split(values.reshape(-1, 2), offsets[1:-1] // 2)) if len(array) else ()


def _points_from_arrow(
    column: pa.ChunkedArray, points_field: pa.Field, field_name: str
) -> tuple[NDArrayF64, ...]:
    """Decode the `points_m` list column (flat 2K floats or K [x, y] pairs) into (K, 2) arrays.

    Raises:
        InvalidArgument: not a list column of numbers; a row that is not 2-D points (odd length, a
            declared `coords_dim` other than 2, pairs of another size) or whose flat length cannot tell
            (x, y) from (x, y, z) points; fewer than 2 points; a NaN or infinite value.
    """
    array = column.combine_chunks()
    if not _is_list_type(array.type):
        raise InvalidArgument(field_name, f"must be a list column, got {array.type}")
    if array.null_count:
        raise InvalidArgument(field_name, "contains null rows")
    declared_dim = _declared_coords_dim(points_field, field_name)
    if _is_list_type(array.type.value_type):
        points = _nested_points(array, field_name)
    else:
        points = _flat_points(array, declared_dim, field_name)
    for row, xy in enumerate(points):
        if len(xy) < 2:
            raise InvalidArgument(field_name, f"row {row}: a polyline needs at least 2 points, got {len(xy)}")
        if not np.all(np.isfinite(xy)):
            raise InvalidArgument(field_name, f"row {row}: contains NaN or infinite values")
    return points


def validate_map(table: pa.Table, source: str) -> MapPredictions:
    """Check a map table against the contract and decode it.

    Raises:
        InvalidArgument: a column is missing or unknown, a label is not in `MAP_CLASSES`, or a value is
            invalid (the field is `<source>:<column>`).
    """
    names = list(table.column_names)
    missing = [c for c in MAP_COLUMNS if c not in names]
    if missing:
        raise InvalidArgument(f"{source}:{missing[0]}", f"missing column (required: {list(MAP_COLUMNS)})")
    unknown = [c for c in names if c not in MAP_COLUMNS]
    if unknown:
        raise InvalidArgument(f"{source}:{unknown[0]}", "unknown column")
    scalars = table.select(["log_id", "timestamp_ns", "label", "score"]).to_pandas()
    log_id = _string_column(scalars["log_id"], f"{source}:log_id")
    timestamp_ns = _integer_column(scalars["timestamp_ns"], f"{source}:timestamp_ns")
    labels = _string_column(scalars["label"], f"{source}:label")
    unknown_labels = sorted(set(labels) - set(MAP_CLASSES))
    if unknown_labels:
        raise InvalidArgument(
            f"{source}:label", f"unknown labels {unknown_labels[:3]}, expected one of {MAP_CLASSES}"
        )
    label_index = {name: i for i, name in enumerate(MAP_CLASSES)}
    score = _float_column(scalars["score"], f"{source}:score")
    points = _points_from_arrow(
        table.column("points_m"), table.schema.field("points_m"), f"{source}:points_m"
    )
    return MapPredictions(
        log_id=tuple(str(v) for v in log_id),
        timestamp_ns=timestamp_ns,
        label=np.asarray([label_index[v] for v in labels], dtype=np.int64),
        score=score,
        points_m=points,
    )


# ------------------------------------------------------------------------------------------ reading


def _read_arrow(path: Path) -> pa.Table:
    try:
        if path.suffix == ".parquet":
            return pa_parquet.read_table(path)
        return pa_feather.read_table(path)
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise InvalidArgument(str(path), f"cannot read table: {exc}") from exc


def read_predictions(directory: Path) -> Predictions:
    """Read and validate a predictions directory.

    Raises:
        NotFound: the directory or its `meta.json` does not exist.
        InvalidArgument: a file is unreadable or breaks the contract; the field names the file and
            column. Rows of samples not in `meta.samples` are rejected.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise NotFound(str(directory), "predictions directory not found")
    meta_path = directory / META_FILE
    if not meta_path.is_file():
        raise NotFound(str(meta_path), "predictions directory has no meta.json (incomplete or not one)")
    try:
        raw = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidArgument(str(meta_path), f"cannot read JSON: {exc}") from exc
    meta = PredictionMeta.from_json(raw, str(meta_path))

    detections = None
    det_path = directory / DETECTIONS_FILE
    if det_path.exists():
        detections = validate_detections(_read_arrow(det_path).to_pandas(), str(det_path))

    map_paths = [directory / name for name in MAP_FILES if (directory / name).exists()]
    if len(map_paths) > 1:
        raise InvalidArgument(str(directory), f"both {MAP_FILES[0]} and {MAP_FILES[1]}; keep one")
    map_elements = validate_map(_read_arrow(map_paths[0]), str(map_paths[0])) if map_paths else None
    if detections is None and map_elements is None:
        raise InvalidArgument(str(directory), f"holds neither {DETECTIONS_FILE} nor a map table")

    predictions = Predictions(directory, meta, detections, map_elements)
    if meta.samples is not None:
        listed = set(meta.samples)
        tables: list[tuple[Path, set[SampleId]]] = []
        if detections is not None:
            tables.append((det_path, _detection_sample_ids(detections)))
        if map_elements is not None:
            tables.append((map_paths[0], map_elements.sample_ids()))
        for path, keys in tables:
            stray = sorted(keys - listed)
            if stray:
                raise InvalidArgument(
                    f"{path}:timestamp_ns", f"sample {stray[0]} is not listed in meta.json samples"
                )
    return predictions


# ------------------------------------------------------------------------------------------ writing


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def write_predictions(
    directory: Path,
    meta: PredictionMeta,
    detections: pd.DataFrame | None = None,
    map_elements: MapPredictions | None = None,
) -> Path:
    """Validate and write a predictions directory (tables first, `meta.json` last, each atomically).

    Args:
        directory: created if missing; existing prediction files in it are replaced.
        meta: the run description.
        detections: rows as in `detections_frame` (None: no detection table).
        map_elements: map predictions (None: no map table).

    Returns:
        The directory.

    Raises:
        InvalidArgument: nothing to write, or a table breaks the contract.
    """
    directory = Path(directory)
    if detections is None and map_elements is None:
        raise InvalidArgument("predictions", "nothing to write: no detections and no map elements")
    det = validate_detections(detections, DETECTIONS_FILE) if detections is not None else None
    table = map_elements.to_table() if map_elements is not None else None
    if table is not None:
        validate_map(table, MAP_FILES[0])
    if meta.samples is not None:
        listed = set(meta.samples)
        keys: set[SampleId] = set()
        if det is not None:
            keys |= _detection_sample_ids(det)
        if map_elements is not None:
            keys |= map_elements.sample_ids()
        stray = sorted(keys - listed)
        if stray:
            raise InvalidArgument("meta.samples", f"sample {stray[0]} has predictions but is not listed")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / META_FILE).unlink(missing_ok=True)  # the directory is incomplete until meta.json exists
    for name in (DETECTIONS_FILE, *MAP_FILES):
        (directory / name).unlink(missing_ok=True)
    if det is not None:
        arrow = pa.Table.from_pandas(det, preserve_index=False)
        _write_atomic(directory / DETECTIONS_FILE, lambda p: pa_feather.write_feather(arrow, p))
    if table is not None:
        _write_atomic(directory / MAP_FILES[0], lambda p: pa_feather.write_feather(table, p))
    text = json.dumps(meta.to_json(), indent=1)
    _write_atomic(directory / META_FILE, lambda p: p.write_text(text))
    return directory


class PredictionWriter:
    """Collects predictions sample by sample and writes the directory on `close()`.

    Every `add_*` call records its sample in `meta.samples`, so a sample with no boxes or no elements
    still counts (its ground truth becomes false negatives); call `add_sample` for a sample where the
    producer output nothing at all.
    """

    def __init__(
        self,
        directory: Path,
        model: str,
        prior: str,
        config: Mapping[str, Any] | None = None,
        split: str = "",
        notes: str = "",
    ) -> None:
        self.directory = Path(directory)
        self._meta = PredictionMeta(
            model=model, prior=prior, config=dict(config or {}), split=split, notes=notes
        )
        self._samples: dict[SampleId, None] = {}
        self._frames: list[pd.DataFrame] = []
        self._map_rows: list[tuple[str, int, int, float, NDArrayF64]] = []
        self._any_detections = False
        self._any_map = False

    def add_sample(self, log_id: str, timestamp_ns: int) -> None:
        """Record that the producer ran on this sample."""
        self._samples[(str(log_id), int(timestamp_ns))] = None

    def add_detections(
        self,
        log_id: str,
        timestamp_ns: int,
        center_m: NDArrayF64,
        size_lwh_m: NDArrayF64,
        yaw_rad: NDArrayF64,
        category: Sequence[str],
        score: NDArrayF64,
        velocity_mps: NDArrayF64 | None = None,
    ) -> None:
        """Add the boxes of one sample (arguments as in `detections_frame`)."""
        self.add_sample(log_id, timestamp_ns)
        self._any_detections = True
        frame = detections_frame(
            log_id, timestamp_ns, center_m, size_lwh_m, yaw_rad, category, score, velocity_mps
        )
        if len(frame):
            self._frames.append(frame)

    def add_map(
        self,
        log_id: str,
        timestamp_ns: int,
        points_m: Iterable[NDArrayF64],
        labels: Sequence[int | str] | NDArrayI64,
        scores: NDArrayF64,
    ) -> None:
        """Add the map elements of one sample.

        Args:
            log_id: the sample's log.
            timestamp_ns: the sample's LiDAR timestamp.
            points_m: P polylines, each (K, 2) ego-frame (x, y), e.g. one (P, K, 2) array.
            labels: P class names or indices into `MAP_CLASSES` (a list or an int array).
            scores: (P,) confidences.
        """
        self.add_sample(log_id, timestamp_ns)
        self._any_map = True
        polylines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points_m]
        score = np.asarray(scores, dtype=np.float64).reshape(-1)
        if not (len(polylines) == len(labels) == len(score)):
            raise InvalidArgument(
                "labels", f"{len(polylines)} polylines, {len(labels)} labels, {len(score)} scores"
            )
        for xy, label, s in zip(polylines, labels, score, strict=True):
            if isinstance(label, str):
                if label not in MAP_CLASSES:
                    raise InvalidArgument("labels", f"unknown map class {label!r}")
                index = MAP_CLASSES.index(label)
            else:
                index = int(label)
                if not 0 <= index < len(MAP_CLASSES):
                    raise InvalidArgument("labels", f"class index {index} outside [0, {len(MAP_CLASSES)})")
            self._map_rows.append((str(log_id), int(timestamp_ns), index, float(s), xy))

    def close(self) -> Path:
        """Validate and write everything; returns the directory."""
        meta = dataclasses.replace(self._meta, samples=tuple(self._samples))
        detections = None
        if self._any_detections:
            detections = (
                pd.concat(self._frames, ignore_index=True)
                if self._frames
                else detections_frame("", 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0))
            )
        map_elements = None
        if self._any_map:
            rows = self._map_rows
            map_elements = MapPredictions(
                log_id=tuple(r[0] for r in rows),
                timestamp_ns=np.asarray([r[1] for r in rows], dtype=np.int64),
                label=np.asarray([r[2] for r in rows], dtype=np.int64),
                score=np.asarray([r[3] for r in rows], dtype=np.float64),
                points_m=tuple(r[4] for r in rows),
            )
        if detections is None and map_elements is None:
            detections = detections_frame(
                "", 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0)
            )
        return write_predictions(self.directory, meta, detections, map_elements)

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
