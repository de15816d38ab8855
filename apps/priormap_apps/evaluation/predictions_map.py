"""The map table (`map.feather` or `map.parquet`) of the predictions directory: columns, decoding, check.

Columns::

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

Notation:
    E: number of map elements (rows of the map table).
    K: number of vertices of one map element.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import pyarrow as pa

from priormap.data.samples import MAP_CLASSES
from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_apps.evaluation.predictions_columns import (
    KEY_COLUMNS,
    SampleId,
    float_column,
    integer_column,
    string_column,
)

MAP_COLUMNS: Final = (*KEY_COLUMNS, "label", "score", "points_m")
COORDS_DIM_KEY: Final = b"coords_dim"
"""Field metadata of a flat `points_m` column: coordinates per point (always b"2" here)."""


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
    log_id = string_column(scalars["log_id"], f"{source}:log_id")
    timestamp_ns = integer_column(scalars["timestamp_ns"], f"{source}:timestamp_ns")
    labels = string_column(scalars["label"], f"{source}:label")
    unknown_labels = sorted(set(labels) - set(MAP_CLASSES))
    if unknown_labels:
        raise InvalidArgument(
            f"{source}:label", f"unknown labels {unknown_labels[:3]}, expected one of {MAP_CLASSES}"
        )
    label_index = {name: i for i, name in enumerate(MAP_CLASSES)}
    score = float_column(scalars["score"], f"{source}:score")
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
