"""Writers of the Argoverse 2 sensor-dataset files (feathers, vector map, raster map) for the synthetic world.

Column names, order and dtypes match the AV2 files (see `tests/fixtures/av2/`), so the official `av2`
readers load the output unchanged.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from pyarrow import feather

from priormap.geometry import SE3, yaw_to_quaternions
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_apps.world.sensors import DOWN_LIDAR_NAME, LIDAR_NAME, CameraModel, extrinsic

GROUND_RASTER_RES_M = 0.3


def _write_table(path: Path, columns: dict[str, pa.Array]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table(columns), str(path), compression="lz4")


def write_calibration(log_dir: Path, rig: tuple[CameraModel, ...]) -> None:
    """`calibration/intrinsics.feather` and `calibration/egovehicle_SE3_sensor.feather`.

    Args:
        log_dir: the log's directory.
        rig: the cameras (the LiDAR extrinsic is added to the extrinsics).
    """
    f64 = pa.float64()
    _write_table(
        log_dir / "calibration" / "intrinsics.feather",
        {
            "sensor_name": pa.array([c.name for c in rig], pa.string()),
            "fx_px": pa.array([c.intrinsics.fx_px for c in rig], f64),
            "fy_px": pa.array([c.intrinsics.fy_px for c in rig], f64),
            "cx_px": pa.array([c.intrinsics.cx_px for c in rig], f64),
            "cy_px": pa.array([c.intrinsics.cy_px for c in rig], f64),
            "k1": pa.array([0.0] * len(rig), f64),
            "k2": pa.array([0.0] * len(rig), f64),
            "k3": pa.array([0.0] * len(rig), f64),
            "height_px": pa.array([c.intrinsics.height_px for c in rig], pa.uint16()),
            "width_px": pa.array([c.intrinsics.width_px for c in rig], pa.uint16()),
        },
    )
    names = [c.name for c in rig] + [LIDAR_NAME, DOWN_LIDAR_NAME]
    poses = [c.ego_T_cam for c in rig] + [extrinsic(LIDAR_NAME), extrinsic(DOWN_LIDAR_NAME)]
    quats = [p.as_quaternion() for p in poses]
    _write_table(
        log_dir / "calibration" / "egovehicle_SE3_sensor.feather",
        {
            "sensor_name": pa.array(names, pa.string()),
            **{k: pa.array([q[i] for q in quats], f64) for i, k in enumerate(("qw", "qx", "qy", "qz"))},
            **{
                k: pa.array([float(p.translation[i]) for p in poses], f64)
                for i, k in enumerate(("tx_m", "ty_m", "tz_m"))
            },
        },
    )


def write_poses(log_dir: Path, timestamps_ns: NDArrayI64, city_T_ego: list[SE3]) -> None:
    """`city_SE3_egovehicle.feather`: one row per timestamp."""
    quats = [p.as_quaternion() for p in city_T_ego]
    f64 = pa.float64()
    _write_table(
        log_dir / "city_SE3_egovehicle.feather",
        {
            "timestamp_ns": pa.array(timestamps_ns, pa.int64()),
            **{k: pa.array([q[i] for q in quats], f64) for i, k in enumerate(("qw", "qx", "qy", "qz"))},
            **{
                k: pa.array([float(p.translation[i]) for p in city_T_ego], f64)
                for i, k in enumerate(("tx_m", "ty_m", "tz_m"))
            },
        },
    )


@dataclass(frozen=True)
class CuboidRow:
    """One annotation row (ego frame at `timestamp_ns`), as in AV2's `annotations.feather`."""

    timestamp_ns: int
    track_uuid: str
    category: str
    length_m: float
    width_m: float
    height_m: float
    yaw_rad: float
    tx_m: float
    ty_m: float
    tz_m: float
    num_interior_pts: int


def write_annotations(log_dir: Path, rows: list[CuboidRow]) -> None:
    """`annotations.feather` (yaw-only rotations, as a wxyz quaternion)."""
    f64 = pa.float64()
    quat = yaw_to_quaternions(np.array([r.yaw_rad for r in rows], dtype=np.float64))
    _write_table(
        log_dir / "annotations.feather",
        {
            "timestamp_ns": pa.array([r.timestamp_ns for r in rows], pa.int64()),
            "track_uuid": pa.array([r.track_uuid for r in rows], pa.string()),
            "category": pa.array([r.category for r in rows], pa.string()),
            "length_m": pa.array([r.length_m for r in rows], f64),
            "width_m": pa.array([r.width_m for r in rows], f64),
            "height_m": pa.array([r.height_m for r in rows], f64),
            **{k: pa.array(quat[:, i], f64) for i, k in enumerate(("qw", "qx", "qy", "qz"))},
            "tx_m": pa.array([r.tx_m for r in rows], f64),
            "ty_m": pa.array([r.ty_m for r in rows], f64),
            "tz_m": pa.array([r.tz_m for r in rows], f64),
            "num_interior_pts": pa.array([r.num_interior_pts for r in rows], pa.int64()),
        },
    )


def write_sweep(path: Path, xyz_ego_m: NDArrayF64, intensity: np.ndarray, laser_number: np.ndarray) -> None:
    """`sensors/lidar/<ts>.feather`: float16 x, y, z in the ego frame, uint8 intensity and laser number.

    `offset_ns` is 0: every point is taken at the sweep timestamp (no rolling motion).
    """
    xyz = xyz_ego_m.astype(np.float16)
    _write_table(
        path,
        {
            "x": pa.array(xyz[:, 0], pa.float16()),
            "y": pa.array(xyz[:, 1], pa.float16()),
            "z": pa.array(xyz[:, 2], pa.float16()),
            "intensity": pa.array(intensity.astype(np.uint8), pa.uint8()),
            "laser_number": pa.array(laser_number.astype(np.uint8), pa.uint8()),
            "offset_ns": pa.array(np.zeros(xyz.shape[0], dtype=np.int32), pa.int32()),
        },
    )


def map_file_name(log_id: str, city_code: str, city_id: int) -> str:
    """AV2's vector map file name; `av2` reads the city code between `____` and `_city_`."""
    return f"log_map_archive_{log_id}____{city_code}_city_{city_id}.json"


def write_map(
    log_dir: Path,
    log_id: str,
    city_code: str,
    city_id: int,
    vector_map: dict[str, Any],
    bounds_m: tuple[float, float, float, float],
) -> None:
    """`map/`: the vector map JSON, a flat ground-height raster and its `img_Sim2_city` (for `build_raster`).

    Args:
        log_dir: the log's directory.
        log_id: the log id.
        city_code: three-letter city code (e.g. `SYN`).
        city_id: number in the map file name.
        vector_map: AV2 vector map content.
        bounds_m: (x_min, y_min, x_max, y_max) covered by the ground-height raster.
    """
    map_dir = log_dir / "map"
    map_dir.mkdir(parents=True, exist_ok=True)
    (map_dir / map_file_name(log_id, city_code, city_id)).write_text(json.dumps(vector_map))
    x0, y0, x1, y1 = bounds_m
    w = math.ceil((x1 - x0) / GROUND_RASTER_RES_M)
    h = math.ceil((y1 - y0) / GROUND_RASTER_RES_M)
    # img = s * (city + t): the raster's (0, 0) cell is at (x0, y0).
    sim2 = {"R": [1.0, 0.0, 0.0, 1.0], "t": [-x0, -y0], "s": 1.0 / GROUND_RASTER_RES_M}
    (map_dir / f"{log_id}___img_Sim2_city.json").write_text(json.dumps(sim2))
    with (map_dir / f"{log_id}_ground_height_surface____{city_code}.npy").open("wb") as f:
        np.save(f, np.zeros((h, w), dtype=np.float16))
