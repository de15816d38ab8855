"""Per-sweep 3D boxes from an AV2 `annotations.feather`, with velocities from track finite differences.

Notation:
    M: number of boxes at one sweep.
    T: number of annotated sweeps in a log.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from priormap.data.samples import Boxes3D
from priormap.errors import InvalidArgument, NotFound
from priormap.geometry import SE3, yaw_from_quaternions
from priormap.typing import NDArrayF64, NDArrayI64

ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
)


class LogAnnotations:
    """The cuboid annotations of one log, indexed by sweep for fast per-sample lookup.

    AV2 annotations are stored in the ego frame of their own sweep, so a box needs no transform for its
    own sample; velocities need the ego poses of the neighbouring annotated sweeps.
    """

    def __init__(self, table: pd.DataFrame, source: str) -> None:
        """Validate and index an annotations table.

        Args:
            table: the dataframe read from `annotations.feather`.
            source: the file path, used in error messages.

        Raises:
            InvalidArgument: a column is missing, a value is not finite, or a quaternion is not unit norm.
        """
        missing = [c for c in ANNOTATION_COLUMNS if c not in table.columns]
        if missing:
            raise InvalidArgument(source, f"annotations lack columns {missing}")
        numeric = table.loc[
            :, ["length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]
        ]
        values = numeric.to_numpy(dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise InvalidArgument(source, "annotations contain NaN or infinite values")
        norms = np.linalg.norm(values[:, 3:7], axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise InvalidArgument(source, "annotations contain a non-unit quaternion")
        self.source = source
        self._table = table.sort_values(["timestamp_ns", "track_uuid"], kind="stable").reset_index(drop=True)
        self.timestamps_ns: NDArrayI64 = np.unique(self._table["timestamp_ns"].to_numpy(dtype=np.int64))
        ts = self._table["timestamp_ns"].to_numpy(dtype=np.int64)
        starts = np.searchsorted(ts, self.timestamps_ns, side="left")
        ends = np.searchsorted(ts, self.timestamps_ns, side="right")
        self._rows = {
            int(t): (int(s), int(e)) for t, s, e in zip(self.timestamps_ns, starts, ends, strict=True)
        }

    def has_timestamp(self, timestamp_ns: int) -> bool:
        """Whether the sweep at `timestamp_ns` is annotated."""
        return int(timestamp_ns) in self._rows

    def _frame(self, timestamp_ns: int) -> pd.DataFrame:
        start, end = self._rows[int(timestamp_ns)]
        return self._table.iloc[start:end]

    def boxes_at(self, timestamp_ns: int, city_T_ego_at: Callable[[int], SE3]) -> Boxes3D:
        """Boxes of one annotated sweep in its ego frame, with velocities in the same frame.

        Velocity of a track at sweep k: its centre is moved into the city frame at the previous and next
        annotated sweeps k-1 and k+1 (where the track appears), differenced over the time between them
        (a central difference when both exist, a one-sided one when only one does), and rotated back into
        the ego frame of sweep k. A track seen only at sweep k gets zero velocity and `velocity_valid`
        False.

        Args:
            timestamp_ns: an annotated sweep time.
            city_T_ego_at: the ego pose lookup for a sweep time (raises `NotFound` when missing).

        Returns:
            The boxes.

        Raises:
            NotFound: the sweep is not annotated.
        """
        timestamp_ns = int(timestamp_ns)
        if timestamp_ns not in self._rows:
            raise NotFound(self.source, f"no annotations at timestamp_ns={timestamp_ns}")
        frame = self._frame(timestamp_ns)
        center = frame.loc[:, ["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)
        quat = frame.loc[:, ["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64)
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        track_ids = tuple(str(t) for t in frame["track_uuid"])

        index = int(np.searchsorted(self.timestamps_ns, timestamp_ns))
        city_T_ego = city_T_ego_at(timestamp_ns)
        center_city = city_T_ego.transform_points(center)
        neighbours: list[tuple[int, dict[str, NDArrayF64]]] = []
        for j in (index - 1, index + 1):
            if 0 <= j < len(self.timestamps_ns):
                t_j = int(self.timestamps_ns[j])
                other = self._frame(t_j)
                pos_city = city_T_ego_at(t_j).transform_points(
                    other.loc[:, ["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)
                )
                neighbours.append(
                    (t_j, dict(zip((str(t) for t in other["track_uuid"]), pos_city, strict=True)))
                )

        velocity_city = np.zeros_like(center)
        valid = np.zeros(len(track_ids), dtype=bool)
        for i, track in enumerate(track_ids):
            seen = [(t, pos[track]) for t, pos in neighbours if track in pos]
            if len(seen) == 2:
                (t0, p0), (t1, p1) = seen
            elif len(seen) == 1:
                (t0, p0), (t1, p1) = sorted(
                    [seen[0], (timestamp_ns, center_city[i])], key=lambda item: item[0]
                )
            else:
                continue
            velocity_city[i] = (p1 - p0) / ((t1 - t0) * 1e-9)
            valid[i] = True
        velocity_ego = velocity_city @ city_T_ego.rotation  # R^T v for every row

        return Boxes3D(
            center_m=center,
            size_lwh_m=frame.loc[:, ["length_m", "width_m", "height_m"]].to_numpy(dtype=np.float64),
            yaw_rad=yaw_from_quaternions(quat),
            velocity_mps=velocity_ego,
            velocity_valid=valid,
            category=tuple(str(c) for c in frame["category"]),
            track_id=track_ids,
            num_interior_pts=(
                frame["num_interior_pts"].to_numpy(dtype=np.int64)
                if "num_interior_pts" in frame.columns
                else np.full(len(frame), -1, dtype=np.int64)  # unknown
            ),
        )
