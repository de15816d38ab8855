"""LiDAR sparse depth checked against the av2 devkit's motion-compensated projection."""

from __future__ import annotations

import numpy as np
import pytest
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from scipy.spatial import cKDTree

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.depth import project_to_camera
from priormap.data.samples import SparseDepth
from priormap.geometry import SE3, PinholeIntrinsics

from .av2_fixture import LOG_ID, annotated_timestamps, make_log_copy

MOVING_TS = annotated_timestamps()[120]  # the ego drives at ~4.5 m/s here


def test_depth_matches_av2_motion_compensated_projection(tmp_path) -> None:
    root = make_log_copy(tmp_path, also_at=(MOVING_TS,))
    reader = AV2Reader(root, "train", ReaderConfig(read_map=False, read_boxes=False))
    loader = AV2SensorDataLoader(root / "train", root / "train")
    sample = reader.read_sample(LOG_ID, MOVING_TS)
    points = reader.lidar_points(LOG_ID, MOVING_TS)
    total = 0
    for cam in sample.cameras:
        assert cam.timestamp_ns != MOVING_TS
        uv, points_cam, valid_av2 = loader.project_ego_to_img_motion_compensated(
            points, cam.name, cam.timestamp_ns, MOVING_TS, LOG_ID
        )
        w, h = cam.intrinsics.width_px, cam.intrinsics.height_px
        ours_rule = (
            (points_cam[:, 2] > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        )
        assert cam.depth is not None
        # av2 culls to [0, W-1) x [0, H-1): its points are a subset of ours.
        assert valid_av2.sum() <= cam.depth.depth_m.size == ours_rule.sum()
        expected = np.concatenate([uv[ours_rule], points_cam[ours_rule, 2:3]], axis=1)
        got = np.concatenate([cam.depth.uv_px, cam.depth.depth_m[:, None]], axis=1).astype(np.float64)
        distance, _ = cKDTree(got).query(expected)
        assert distance.max() < 2e-3
        total += got.shape[0]
    assert total > 1000


def test_motion_compensation_moves_points_when_ego_drives(tmp_path) -> None:
    root = make_log_copy(tmp_path, also_at=(MOVING_TS,))
    reader = AV2Reader(root, "train", ReaderConfig(read_map=False, read_boxes=False, read_images=False))
    cam = reader.read_sample(LOG_ID, MOVING_TS).cameras[0]  # ring_front_center
    city_T_lidar_ego = reader.city_T_ego(LOG_ID, MOVING_TS)
    city_T_cam_ego = reader.city_T_ego(LOG_ID, cam.timestamp_ns)
    forward_m = (city_T_cam_ego.inverse() @ city_T_lidar_ego).translation[0]
    assert forward_m < -0.03  # the ego has moved ~5 cm forward by the time the image is taken
    points = np.array([[20.0, 0.0, 1.4], [30.0, 1.0, 1.0]])
    still = project_to_camera(points, cam.intrinsics, cam.ego_T_cam)
    moved = project_to_camera(points, cam.intrinsics, cam.ego_T_cam, city_T_lidar_ego, city_T_cam_ego)
    np.testing.assert_allclose(moved.depth_m - still.depth_m, forward_m, atol=2e-3)


def test_depth_keeps_points_in_front_and_inside() -> None:
    intrinsics = PinholeIntrinsics(100.0, 100.0, 50.0, 40.0, 100, 80)
    # Camera looking along ego +x (AV2 camera frame: z forward, x right, y down).
    ego_T_cam = SE3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros(3))
    points = np.array([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [10.0, 20.0, 0.0], [5.0, -1.0, 0.5]])
    depth = project_to_camera(points, intrinsics, ego_T_cam)
    np.testing.assert_allclose(depth.depth_m, [10.0, 5.0])
    np.testing.assert_allclose(depth.uv_px, [[50.0, 40.0], [70.0, 30.0]])
    dense = depth.to_dense()
    assert dense.shape == (80, 100) and dense[40, 50] == 10.0 and dense[30, 70] == 5.0
    assert np.count_nonzero(dense) == 2


def test_dense_depth_nearest_point_wins() -> None:
    sparse = SparseDepth(np.array([[3.2, 1.5], [3.7, 1.9], [0.0, 0.0]]), np.array([9.0, 4.0, 7.0]), 8, 4)
    dense = sparse.to_dense()
    assert dense[1, 3] == 4.0 and dense[0, 0] == 7.0
    with pytest.raises(ValueError, match="outside"):
        SparseDepth(np.array([[8.0, 0.0]]), np.array([1.0]), 8, 4)
