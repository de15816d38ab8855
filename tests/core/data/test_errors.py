"""Bad input gives a clear error naming the file; the reader never yields a wrong sample."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from priormap.data.av2_reader import AV2Reader
from priormap.data.samples import RING_CAMERAS
from priormap.errors import InvalidArgument, NotFound

from .av2_fixture import LIDAR_TS, LOG_ID, make_log_copy


def log_dir(root: Path) -> Path:
    return root / "train" / LOG_ID


def test_missing_camera_names_the_camera_directory(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path, cameras=tuple(c for c in RING_CAMERAS if c != "ring_side_left"))
    with pytest.raises(NotFound) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(log_dir(root) / "sensors" / "cameras" / "ring_side_left")


def test_missing_pose_names_the_pose_file(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    path = log_dir(root) / "city_SE3_egovehicle.feather"
    poses = pd.read_feather(path)
    poses[poses.timestamp_ns != LIDAR_TS].reset_index(drop=True).to_feather(path)
    with pytest.raises(NotFound) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(path)
    assert str(LIDAR_TS) in info.value.message


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_jpeg_names_the_image(tmp_path: Path, damage: str) -> None:
    root = make_log_copy(tmp_path)
    jpg = next((log_dir(root) / "sensors" / "cameras" / "ring_rear_right").glob("*.jpg"))
    data = jpg.read_bytes()
    jpg.write_bytes(data[: len(data) // 2] if damage == "truncate" else b"not a jpeg at all" * 10)
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(jpg)


@pytest.mark.parametrize(
    "relative",
    [
        f"sensors/lidar/{LIDAR_TS}.feather",
        "annotations.feather",
        "calibration/intrinsics.feather",
        "calibration/egovehicle_SE3_sensor.feather",
        "city_SE3_egovehicle.feather",
    ],
)
def test_corrupt_feather_names_the_file(tmp_path: Path, relative: str) -> None:
    root = make_log_copy(tmp_path)
    path = log_dir(root) / relative
    path.write_bytes(b"ARROW1" + b"\x00" * 64)
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(path)


@pytest.mark.parametrize("layer", ["lane_segments", "drivable_areas", "pedestrian_crossings"])
def test_map_without_layer_names_the_map(tmp_path: Path, layer: str) -> None:
    root = make_log_copy(tmp_path)
    path = next((log_dir(root) / "map").glob("log_map_archive_*.json"))
    data = json.loads(path.read_text())
    del data[layer]
    path.write_text(json.dumps(data))
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(path)
    assert layer in info.value.message


def test_missing_or_broken_map_file(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    path = next((log_dir(root) / "map").glob("log_map_archive_*.json"))
    path.write_text("{ not json")
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(path)
    path.unlink()
    with pytest.raises(NotFound) as missing:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert missing.value.field == str(log_dir(root) / "map")


def test_image_size_disagreeing_with_calibration(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    path = log_dir(root) / "calibration" / "intrinsics.feather"
    table = pd.read_feather(path)
    table.loc[table.sensor_name == "ring_front_left", "width_px"] += 4
    table.to_feather(path)
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert "ring_front_left" in info.value.field and "calibration says" in info.value.message


def test_unannotated_sweep_of_an_annotated_log(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    path = log_dir(root) / "annotations.feather"
    table = pd.read_feather(path)
    table[table.timestamp_ns != LIDAR_TS].reset_index(drop=True).to_feather(path)
    with pytest.raises(NotFound) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(path)


def test_bad_quaternion_in_calibration(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    path = log_dir(root) / "calibration" / "egovehicle_SE3_sensor.feather"
    table = pd.read_feather(path)
    table.loc[0, "qw"] = 3.0
    table.to_feather(path)
    with pytest.raises(InvalidArgument) as info:
        AV2Reader(root, "train").read_sample(LOG_ID, LIDAR_TS)
    assert info.value.field == str(log_dir(root) / "calibration")


def test_unknown_split_log_and_timestamp(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path)
    with pytest.raises(NotFound):
        AV2Reader(root, "val")
    reader = AV2Reader(root, "train")
    with pytest.raises(NotFound) as unknown_log:
        reader.read_sample("no-such-log", LIDAR_TS)
    assert "no-such-log" in unknown_log.value.field
    with pytest.raises(NotFound) as no_sweep:
        reader.read_sample(LOG_ID, LIDAR_TS + 1)
    assert no_sweep.value.field.endswith(f"{LIDAR_TS + 1}.feather")
