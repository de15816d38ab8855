"""Reader output checked against what the av2 devkit reads from the same real fixture files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.structures.cuboid import CuboidList

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.samples import RING_CAMERAS
from priormap.errors import NotFound

from .av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LIDAR_TS, LOG_ID, annotated_timestamps, make_log_copy


@pytest.fixture(scope="module")
def reader() -> AV2Reader:
    return AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT)


@pytest.fixture(scope="module")
def loader() -> AV2SensorDataLoader:
    return AV2SensorDataLoader(FIXTURE_ROOT / FIXTURE_SPLIT, FIXTURE_ROOT / FIXTURE_SPLIT)


def test_log_listing_and_city(reader: AV2Reader, loader: AV2SensorDataLoader) -> None:
    assert reader.log_ids() == loader.get_log_ids() == [LOG_ID]
    assert reader.lidar_timestamps(LOG_ID) == loader.get_ordered_log_lidar_timestamps(LOG_ID) == [LIDAR_TS]
    assert reader.city_name(LOG_ID) == loader.get_city_name(LOG_ID) == "PIT"


@pytest.mark.parametrize("timestamp_ns", [LIDAR_TS, 315973158060073000, 315973173459753000])
def test_pose_matches_av2(reader: AV2Reader, loader: AV2SensorDataLoader, timestamp_ns: int) -> None:
    ours = reader.city_T_ego(LOG_ID, timestamp_ns)
    theirs = loader.get_city_SE3_ego(LOG_ID, timestamp_ns)
    np.testing.assert_allclose(ours.rotation, theirs.rotation, atol=1e-9)
    np.testing.assert_allclose(ours.translation, theirs.translation, atol=1e-9)


@pytest.mark.parametrize("camera", RING_CAMERAS)
def test_calibration_matches_av2(reader: AV2Reader, loader: AV2SensorDataLoader, camera: str) -> None:
    ours = reader.calibration(LOG_ID)[camera]
    theirs = loader.get_log_pinhole_camera(LOG_ID, camera)
    np.testing.assert_allclose(ours.intrinsics.K, theirs.intrinsics.K, rtol=1e-12)
    assert (ours.intrinsics.width_px, ours.intrinsics.height_px) == (theirs.width_px, theirs.height_px)
    np.testing.assert_allclose(ours.ego_T_cam.as_matrix(), theirs.ego_SE3_cam.transform_matrix, atol=1e-9)
    # The extrinsics (cam_T_ego) av2 uses for projection are our inverse.
    np.testing.assert_allclose(ours.ego_T_cam.inverse().as_matrix(), theirs.extrinsics, atol=1e-9)


def test_boxes_match_av2_cuboids(reader: AV2Reader, loader: AV2SensorDataLoader) -> None:
    boxes = reader.boxes(LOG_ID, LIDAR_TS)
    assert boxes is not None
    theirs = loader.get_labels_at_lidar_timestamp(LOG_ID, LIDAR_TS)
    assert len(boxes) == len(theirs) == 47
    # Match by centre (the devkit's CuboidList carries no track ids).
    order = [int(np.argmin(np.linalg.norm(theirs.xyz_center_m - c, axis=1))) for c in boxes.center_m]
    assert sorted(order) == list(range(len(theirs)))
    np.testing.assert_allclose(boxes.center_m, theirs.xyz_center_m[order], atol=1e-9)
    np.testing.assert_allclose(boxes.size_lwh_m, theirs.dims_lwh_m[order], atol=1e-9)
    assert boxes.category == tuple(theirs.categories[i] for i in order)
    rotations = np.stack([theirs.cuboids[i].dst_SE3_object.rotation for i in order])
    np.testing.assert_allclose(np.cos(boxes.yaw_rad), rotations[:, 0, 0], atol=1e-9)
    np.testing.assert_allclose(np.sin(boxes.yaw_rad), rotations[:, 1, 0], atol=1e-9)
    np.testing.assert_allclose(boxes.corners_m(), theirs.vertices_m[order], atol=1e-9)


def test_velocity_matches_independent_av2_finite_difference(
    reader: AV2Reader, loader: AV2SensorDataLoader
) -> None:
    stamps = annotated_timestamps()
    k = 120  # the ego drives at ~4.5 m/s here (it stands still for the first ~5 s)
    prev_t, t, next_t = stamps[k - 1], stamps[k], stamps[k + 1]
    boxes = reader.boxes(LOG_ID, t)
    assert boxes is not None

    table = pd.read_feather(FIXTURE_ROOT / FIXTURE_SPLIT / LOG_ID / "annotations.feather")

    def city_centres(ts: int) -> dict[str, np.ndarray]:
        rows = table[table.timestamp_ns == ts]
        cubes = CuboidList.from_dataframe(rows).transform(loader.get_city_SE3_ego(LOG_ID, ts))
        return dict(zip(rows.track_uuid, cubes.xyz_center_m, strict=True))

    before, after = city_centres(prev_t), city_centres(next_t)
    ego_SE3_city = loader.get_city_SE3_ego(LOG_ID, t).inverse()
    checked = 0
    for i, track in enumerate(boxes.track_id):
        if track in before and track in after:
            v_city = (after[track] - before[track]) / ((next_t - prev_t) * 1e-9)
            np.testing.assert_allclose(boxes.velocity_mps[i], ego_SE3_city.rotation @ v_city, atol=1e-9)
            assert boxes.velocity_valid[i]
            checked += 1
    assert checked > 20
    # Static objects stay still in the city although the ego moves: the ego motion is compensated.
    ego_speed = np.linalg.norm(
        loader.get_city_SE3_ego(LOG_ID, next_t).translation
        - loader.get_city_SE3_ego(LOG_ID, prev_t).translation
    ) / ((next_t - prev_t) * 1e-9)
    assert ego_speed > 1.0
    static = np.array([c in ("BOLLARD", "SIGN") for c in boxes.category])
    assert static.sum() > 0
    assert np.all(np.linalg.norm(boxes.velocity_mps[static, :2], axis=1) < 0.5)


def test_velocity_one_sided_at_log_start(reader: AV2Reader) -> None:
    stamps = annotated_timestamps()
    first = reader.boxes(LOG_ID, stamps[0])
    second = reader.boxes(LOG_ID, stamps[1])
    assert first is not None and second is not None
    shared = set(first.track_id) & set(second.track_id)
    assert shared
    new_tracks = set(first.track_id) - set(second.track_id)
    for track in new_tracks:
        i = first.track_id.index(track)
        assert not first.velocity_valid[i]
        assert np.all(first.velocity_mps[i] == 0)


def test_sample_end_to_end_on_copy_with_images(tmp_path) -> None:
    root = make_log_copy(tmp_path, split="val")
    reader = AV2Reader(root, "val")
    loader = AV2SensorDataLoader(root / "val", root / "val")
    sample = reader.read_sample(LOG_ID, LIDAR_TS)
    assert (sample.log_id, sample.split, sample.city_name, sample.timestamp_ns) == (
        LOG_ID,
        "val",
        "PIT",
        LIDAR_TS,
    )
    assert tuple(c.name for c in sample.cameras) == RING_CAMERAS
    np.testing.assert_allclose(
        sample.city_T_ego.as_matrix(), loader.get_city_SE3_ego(LOG_ID, LIDAR_TS).transform_matrix, atol=1e-9
    )
    for cam in sample.cameras:
        expected = loader.get_closest_img_fpath(LOG_ID, cam.name, LIDAR_TS)
        assert cam.image_path == str(expected)
        assert cam.timestamp_ns == int(expected.stem) != LIDAR_TS
        pinhole = loader.get_log_pinhole_camera(LOG_ID, cam.name)
        assert cam.image is not None and cam.image.shape == (pinhole.height_px, pinhole.width_px, 3)
        np.testing.assert_allclose(cam.intrinsics.K, pinhole.intrinsics.K, rtol=1e-12)
        assert cam.depth is not None and cam.depth.depth_m.size > 0
    assert sample.boxes is not None and len(sample.boxes) == 47
    assert sample.map_polylines is not None and len(sample.map_polylines) > 0


def test_reader_config_skips_parts(tmp_path) -> None:
    root = make_log_copy(tmp_path)
    config = ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=False)
    sample = AV2Reader(root, "train", config).read_sample(LOG_ID, LIDAR_TS)
    assert all(c.image is None and c.depth is None for c in sample.cameras)
    assert sample.boxes is None and sample.map_polylines is None


def test_sample_of_a_log_without_images_reads_without_them() -> None:
    # The real fixture log has LiDAR, calibration and annotations but no camera images.
    reader = AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT, ReaderConfig(read_images=False))
    sample = reader.read_sample(LOG_ID, LIDAR_TS)
    assert tuple(c.name for c in sample.cameras) == RING_CAMERAS
    for cam in sample.cameras:
        assert cam.image is None and cam.image_path == "" and cam.timestamp_ns == LIDAR_TS
        assert cam.intrinsics == reader.calibration(LOG_ID)[cam.name].intrinsics
        assert cam.depth is not None
    assert sum(cam.depth.depth_m.size for cam in sample.cameras if cam.depth is not None) > 1000
    assert sample.boxes is not None and len(sample.boxes) == 47
    assert sample.map_polylines is not None and len(sample.map_polylines) > 0
    assert not reader.has_ring_images(LOG_ID, LIDAR_TS)
    with pytest.raises(NotFound, match="ring_front_center"):
        AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT).read_sample(LOG_ID, LIDAR_TS)  # images asked for


def test_reader_without_images_keeps_the_images_that_exist(tmp_path) -> None:
    root = make_log_copy(tmp_path, cameras=RING_CAMERAS[:3])  # images of three cameras only
    reader = AV2Reader(root, "train", ReaderConfig(read_images=False, read_depth=False))
    cameras = reader.read_sample(LOG_ID, LIDAR_TS).cameras
    loader = AV2SensorDataLoader(root / "train", root / "train")
    for cam in cameras[:3]:
        assert cam.image_path == str(loader.get_closest_img_fpath(LOG_ID, cam.name, LIDAR_TS))
        assert cam.timestamp_ns != LIDAR_TS
    assert all(cam.image_path == "" and cam.timestamp_ns == LIDAR_TS for cam in cameras[3:])
    assert not reader.has_ring_images(LOG_ID, LIDAR_TS)
