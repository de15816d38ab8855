"""`detections.feather` of the predictions directory: its columns, its rows built from boxes, its check.

Columns (the columns the official `av2` detection evaluator reads, plus the sample key)::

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

Notation:
    M: number of detections (rows of `detections.feather`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
import pandas as pd

from priormap.data.samples import Boxes3D
from priormap.errors import InvalidArgument
from priormap.geometry import yaw_to_quaternions
from priormap.typing import NDArrayF64
from priormap_apps.evaluation.predictions_columns import (
    KEY_COLUMNS,
    SampleId,
    float_column,
    integer_column,
    string_column,
)

CUBOID_COLUMNS: Final = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
DETECTION_COLUMNS: Final = (*KEY_COLUMNS, "category", "score", *CUBOID_COLUMNS)
OPTIONAL_DETECTION_COLUMNS: Final = ("vx_mps", "vy_mps", "track_uuid")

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


def detection_sample_ids(frame: pd.DataFrame) -> set[SampleId]:
    """The samples that have at least one row in a detections frame."""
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
    out["log_id"] = string_column(frame["log_id"], f"{source}:log_id").to_numpy()
    out["timestamp_ns"] = integer_column(frame["timestamp_ns"], f"{source}:timestamp_ns")
    category = string_column(frame["category"], f"{source}:category")
    unknown_categories = sorted(set(category) - ANNOTATION_CATEGORIES)
    if unknown_categories:
        raise InvalidArgument(
            f"{source}:category", f"unknown AV2 categories {unknown_categories[:3]} (names are upper case)"
        )
    out["category"] = category.to_numpy()
    for column in ("score", *CUBOID_COLUMNS):
        out[column] = float_column(frame[column], f"{source}:{column}")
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
            out[column] = float_column(frame[column], f"{source}:{column}")
    if "track_uuid" in frame.columns:
        out["track_uuid"] = frame["track_uuid"].astype(object).to_numpy()
    return out
