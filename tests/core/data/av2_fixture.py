"""Test helpers: the real AV2 fixture log and temporary copies of it with small random images."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from av2.utils.io import read_feather
from PIL import Image

from priormap.data.samples import RING_CAMERAS
from tests.support import FIXTURES

FIXTURE_ROOT = FIXTURES / "av2"
FIXTURE_SPLIT = "logs"
LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
FIXTURE_LOG = FIXTURE_ROOT / FIXTURE_SPLIT / LOG_ID
LIDAR_TS = 315973157959879000
IMAGE_DOWNSCALE = 16
CAMERA_OFFSET_NS = 10_000_000  # images ~10 ms after the sweep, snapped to a recorded pose


def annotated_timestamps() -> list[int]:
    table = read_feather(FIXTURE_LOG / "annotations.feather")
    return sorted(int(t) for t in table["timestamp_ns"].unique())


def make_log_copy(
    tmp_path: Path,
    split: str = "train",
    extra_sweeps: int = 0,
    cameras: tuple[str, ...] = RING_CAMERAS,
    seed: int = 0,
    also_at: tuple[int, ...] = (),
) -> Path:
    """Copy the fixture log to `tmp_path/<split>/<log>` with small random JPEGs for `cameras`.

    The intrinsics are rewritten for images `IMAGE_DOWNSCALE` times smaller than AV2's (so the copy is
    self-consistent); each image is stamped with the recorded pose time nearest to sweep time + 10 ms
    (within av2's half-frame tolerance), so LiDAR-to-image motion compensation is exercised.
    `extra_sweeps` more LiDAR sweeps (copies of the one real sweep) are added at the next annotated
    timestamps, giving a 10 Hz log of `1 + extra_sweeps` sweeps; `also_at` adds sweeps at given times.

    Returns:
        The dataset root (`tmp_path`).
    """
    rng = np.random.default_rng(seed)
    log_dir = tmp_path / split / LOG_ID
    shutil.copytree(FIXTURE_LOG, log_dir)
    intrinsics = read_feather(log_dir / "calibration" / "intrinsics.feather")
    width = intrinsics["width_px"] // IMAGE_DOWNSCALE
    height = intrinsics["height_px"] // IMAGE_DOWNSCALE
    intrinsics["fx_px"] = intrinsics["fx_px"] * width / intrinsics["width_px"]
    intrinsics["cx_px"] = intrinsics["cx_px"] * width / intrinsics["width_px"]
    intrinsics["fy_px"] = intrinsics["fy_px"] * height / intrinsics["height_px"]
    intrinsics["cy_px"] = intrinsics["cy_px"] * height / intrinsics["height_px"]
    intrinsics["width_px"], intrinsics["height_px"] = width, height
    intrinsics.to_feather(log_dir / "calibration" / "intrinsics.feather")
    sizes = intrinsics.set_index("sensor_name")

    pose_ts = read_feather(log_dir / "city_SE3_egovehicle.feather")["timestamp_ns"].to_numpy()
    sweeps = [LIDAR_TS, *[t for t in annotated_timestamps() if t > LIDAR_TS][:extra_sweeps], *also_at]
    lidar_src = log_dir / "sensors" / "lidar" / f"{LIDAR_TS}.feather"
    for sweep in sweeps[1:]:
        shutil.copy(lidar_src, log_dir / "sensors" / "lidar" / f"{sweep}.feather")
    for cam in cameras:
        cam_dir = log_dir / "sensors" / "cameras" / cam
        cam_dir.mkdir(parents=True)
        w, h = int(sizes.loc[cam, "width_px"]), int(sizes.loc[cam, "height_px"])
        for sweep in sweeps:
            nearest = int(pose_ts[np.argmin(np.abs(pose_ts - (sweep + CAMERA_OFFSET_NS)))])
            stamp = nearest if abs(nearest - sweep) < 16_000_000 else sweep
            pixels = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(cam_dir / f"{stamp}.jpg", quality=90)
    return tmp_path
