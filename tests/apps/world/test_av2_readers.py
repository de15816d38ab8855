"""The official av2 readers load the synthetic world unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.datasets.sensor.constants import RingCameras
from av2.map.map_api import ArgoverseStaticMap, RasterLayerType
from av2.structures.sweep import Sweep

from priormap_apps.world.generate import CITY_CODE
from tests.support import FIXTURES

FIXTURE = FIXTURES / "av2" / "logs" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def _logs(world: Path) -> list[dict[str, object]]:
    logs: list[dict[str, object]] = json.loads((world / "world.json").read_text())["logs"]
    return logs


def test_world_json_lists_both_splits(tiny_world: Path) -> None:
    logs = _logs(tiny_world)
    assert [log["split"] for log in logs] == ["train", "val"]
    for log in logs:
        assert (tiny_world / str(log["split"]) / str(log["log_id"])).is_dir()


def test_sensor_dataloader_reads_poses_calibration_images_and_labels(tiny_world: Path) -> None:
    for log in _logs(tiny_world):
        split_dir = tiny_world / str(log["split"])
        log_id = str(log["log_id"])
        loader = AV2SensorDataLoader(data_dir=split_dir, labels_dir=split_dir)
        assert log_id in loader.get_log_ids()
        assert loader.get_city_name(log_id) == CITY_CODE
        lidar_ts = loader.get_ordered_log_lidar_timestamps(log_id)
        assert len(lidar_ts) == log["num_frames"]
        assert lidar_ts[0] == log["start_timestamp_ns"] and lidar_ts[-1] == log["end_timestamp_ns"]
        for ts in lidar_ts:
            pose = loader.get_city_SE3_ego(log_id, ts)
            assert np.allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-9)
            for cam in RingCameras:
                path = loader.get_closest_img_fpath(log_id, cam.value, ts)
                assert path is not None and path.name == f"{ts}.jpg" and path.exists()
            sweep = Sweep.from_feather(loader.get_lidar_fpath(log_id, ts))
            assert sweep.xyz.shape[0] > 1000
            labels = loader.get_labels_at_lidar_timestamp(log_id, ts)
            assert len(labels) > 0
        cam = loader.get_log_pinhole_camera(log_id, "ring_front_center")
        assert cam.width_px < cam.height_px  # portrait, as on the real rig
        side = loader.get_log_pinhole_camera(log_id, "ring_side_left")
        assert side.width_px == 64 and side.height_px == 48
        # The camera's optical axis points along +x of the ego frame for the front camera.
        assert cam.ego_SE3_cam.rotation[:, 2] @ np.array([1.0, 0.0, 0.0]) > 0.99


def test_feather_columns_and_dtypes_match_the_real_fixture(tiny_world: Path) -> None:
    log = _logs(tiny_world)[0]
    log_dir = tiny_world / str(log["split"]) / str(log["log_id"])
    lidar = sorted((log_dir / "sensors" / "lidar").glob("*.feather"))[0]
    real_lidar = sorted((FIXTURE / "sensors" / "lidar").glob("*.feather"))[0]
    pairs = [
        ("annotations.feather", "annotations.feather"),
        ("city_SE3_egovehicle.feather", "city_SE3_egovehicle.feather"),
        ("calibration/intrinsics.feather", "calibration/intrinsics.feather"),
        ("calibration/egovehicle_SE3_sensor.feather", "calibration/egovehicle_SE3_sensor.feather"),
    ]
    for ours, theirs in pairs:
        a, b = pd.read_feather(log_dir / ours), pd.read_feather(FIXTURE / theirs)
        assert list(a.columns) == list(b.columns), ours
        assert list(a.dtypes) == list(b.dtypes), ours
    a, b = pd.read_feather(lidar), pd.read_feather(real_lidar)
    assert list(a.columns) == list(b.columns) and list(a.dtypes) == list(b.dtypes)


def test_annotations_have_consistent_tracks(tiny_world: Path) -> None:
    log = _logs(tiny_world)[0]
    ann = pd.read_feather(tiny_world / str(log["split"]) / str(log["log_id"]) / "annotations.feather")
    assert set(ann["category"]) >= {"REGULAR_VEHICLE", "PEDESTRIAN"}
    sizes = ann.groupby("track_uuid")[["length_m", "width_m", "height_m"]].nunique()
    assert (sizes == 1).all().all()  # a track keeps its size over time
    assert (ann["num_interior_pts"] > 0).any()
    q = ann[["qw", "qx", "qy", "qz"]].to_numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_static_map_reads_lanes_crossings_drivable_areas(tiny_world: Path) -> None:
    log = _logs(tiny_world)[0]
    map_dir = tiny_world / str(log["split"]) / str(log["log_id"]) / "map"
    avm = ArgoverseStaticMap.from_map_dir(map_dir, build_raster=True)
    lanes = avm.get_scenario_lane_segments()
    assert len(lanes) > 50
    marks = {ls.left_mark_type.value for ls in lanes} | {ls.right_mark_type.value for ls in lanes}
    assert {"SOLID_WHITE", "NONE"} <= marks and ("DASHED_WHITE" in marks or "DASHED_YELLOW" in marks)
    assert any(ls.is_intersection for ls in lanes)
    # Lane graph: successors refer to existing lanes.
    ids = {ls.id for ls in lanes}
    assert all(s in ids for ls in lanes for s in ls.successors)
    crossings = avm.get_scenario_ped_crossings()
    assert len(crossings) > 0 and crossings[0].edge1.xyz.shape == (2, 3)
    areas = avm.get_scenario_vector_drivable_areas()
    assert len(areas) > 0
    # The ego drives inside the drivable area raster at every pose.
    loader = AV2SensorDataLoader(data_dir=map_dir.parents[1], labels_dir=map_dir.parents[1])
    poses = [
        loader.get_city_SE3_ego(str(log["log_id"]), ts)
        for ts in loader.get_ordered_log_lidar_timestamps(str(log["log_id"]))
    ]
    xyz = np.array([p.translation for p in poses])
    assert avm.get_raster_layer_points_boolean(xyz, layer_name=RasterLayerType.DRIVABLE_AREA).all()
    assert np.allclose(avm.append_height_to_2d_city_pt_cloud(xyz[:, :2])[:, 2], 0.0)
