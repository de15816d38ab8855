"""Augmentations keep images, intrinsics, depth, boxes, polylines and prior points consistent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from priormap.data.augment import (
    BevAug,
    ImageAug,
    ImageAugConfig,
    augment_boxes,
    augment_camera,
    augment_points,
    augment_polylines,
    augment_sample_bev,
    augment_sample_images,
    draw_image_aug,
)
from priormap.data.av2_reader import AV2Reader
from priormap.data.depth import project_to_camera
from priormap.data.samples import CameraFrame, Sample

from .av2_fixture import LIDAR_TS, LOG_ID, make_log_copy

AUGS = [
    BevAug(rotation_rad=0.3),
    BevAug(rotation_rad=-1.1, scale=1.07),
    BevAug(rotation_rad=0.4, scale=0.93, flip_y=True),
    BevAug(rotation_rad=2.0, flip_x=True, flip_y=True),
]


@pytest.fixture(scope="module")
def reader(tmp_path_factory: pytest.TempPathFactory) -> AV2Reader:
    return AV2Reader(make_log_copy(tmp_path_factory.mktemp("aug")), "train")


@pytest.fixture(scope="module")
def sample(reader: AV2Reader) -> Sample:
    return reader.read_sample(LOG_ID, LIDAR_TS)


def project(k: np.ndarray, cam_from_x: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) points through a 4x4 frame-to-camera matrix."""
    p = points @ cam_from_x[:3, :3].T + cam_from_x[:3, 3]
    uvw = p @ k.T
    return uvw[:, :2] / uvw[:, 2:3]


def visible_corners(sample: Sample, cam_index: int) -> np.ndarray:
    """Box corners (ego frame) that lie in front of camera `cam_index`."""
    assert sample.boxes is not None
    corners = sample.boxes.corners_m().reshape(-1, 3)
    cam_T_ego = sample.cameras[cam_index].ego_T_cam.inverse()
    in_front = cam_T_ego.transform_points(corners)[:, 2] > 1.0
    assert in_front.sum() > 10
    return corners[in_front]


def smooth_camera(camera: CameraFrame) -> CameraFrame:
    h, w = camera.intrinsics.height_px, camera.intrinsics.width_px
    v, u = np.mgrid[0:h, 0:w]
    image = np.stack([u * 255 / w, v * 255 / h, np.full_like(u, 128)], axis=-1).astype(np.uint8)
    return dataclasses.replace(camera, image=image)


@pytest.mark.parametrize("cam_index", [0, 1, 5])
def test_image_aug_moves_projections_with_the_pixels(sample: Sample, cam_index: int) -> None:
    camera = smooth_camera(sample.cameras[cam_index])
    aug = draw_image_aug(camera.intrinsics, ImageAugConfig(64, 48, (1.2, 1.4), 1.0), np.random.default_rng(3))
    assert (aug.crop_x_px, aug.crop_y_px) != (0, 0)
    out = augment_camera(camera, aug)
    assert out.image is not None and out.image.shape == (48, 64, 3)
    corners = visible_corners(sample, cam_index)
    cam_T_ego = camera.ego_T_cam.inverse().as_matrix()
    before = project(camera.intrinsics.K, cam_T_ego, corners)
    after = project(out.intrinsics.K, cam_T_ego, corners)
    sx = aug.resized_width_px / camera.intrinsics.width_px
    sy = aug.resized_height_px / camera.intrinsics.height_px
    expected = before * [sx, sy] - [aug.crop_x_px, aug.crop_y_px]
    np.testing.assert_allclose(after, expected, atol=1e-6)
    # The image content moved the same way: the gradient value at a point's pixel is preserved.
    assert camera.image is not None
    inside = (after[:, 0] >= 1) & (after[:, 0] < 63) & (after[:, 1] >= 1) & (after[:, 1] < 47)
    for (u0, v0), (u1, v1) in zip(before[inside], after[inside], strict=True):
        old = camera.image[int(v0), int(u0), :2].astype(float)
        new = out.image[int(v1), int(u1), :2].astype(float)
        np.testing.assert_allclose(new, old, atol=255 / 48 * 2.5)


def test_image_aug_moves_depth_with_the_intrinsics(reader: AV2Reader, sample: Sample) -> None:
    camera = sample.cameras[2]
    aug = ImageAug(
        resized_width_px=160, resized_height_px=120, crop_x_px=30, crop_y_px=40, width_px=96, height_px=64
    )
    out = augment_camera(camera, aug)
    assert camera.depth is not None and out.depth is not None
    assert 0 < out.depth.depth_m.size < camera.depth.depth_m.size
    # Re-projecting the LiDAR sweep with the new intrinsics gives the same depth points.
    points = reader.lidar_points(LOG_ID, LIDAR_TS)
    poses = (reader.city_T_ego(LOG_ID, LIDAR_TS), reader.city_T_ego(LOG_ID, camera.timestamp_ns))
    direct = project_to_camera(points, out.intrinsics, camera.ego_T_cam, *poses)
    ours = np.concatenate([out.depth.uv_px, out.depth.depth_m[:, None]], axis=1)
    theirs = np.concatenate([direct.uv_px, direct.depth_m[:, None]], axis=1)
    assert abs(ours.shape[0] - theirs.shape[0]) <= 3  # points exactly on the crop edge may round either way
    distance, _ = cKDTree(theirs).query(ours)
    assert distance.max() < 1e-4


@pytest.mark.parametrize("aug", AUGS)
def test_bev_aug_of_boxes_commutes_with_moving_corners(sample: Sample, aug: BevAug) -> None:
    assert sample.boxes is not None
    moved = augment_boxes(sample.boxes, aug)
    a = aug.linear()
    expected = sample.boxes.corners_m() @ a.T  # (M, 8, 3)
    got = moved.corners_m()
    for e, g in zip(expected, got, strict=True):  # same corner set (a mirror reorders them)
        d = np.linalg.norm(e[:, None, :] - g[None, :, :], axis=-1)
        assert d.min(axis=1).max() < 1e-9
    np.testing.assert_allclose(moved.velocity_mps, sample.boxes.velocity_mps @ a.T, atol=1e-12)
    np.testing.assert_allclose(moved.size_lwh_m, sample.boxes.size_lwh_m * aug.scale)
    heading = np.stack([np.cos(sample.boxes.yaw_rad), np.sin(sample.boxes.yaw_rad)], 1) @ a[:2, :2].T
    np.testing.assert_allclose(
        np.cos(moved.yaw_rad), heading[:, 0] / np.linalg.norm(heading, axis=1), atol=1e-9
    )


@pytest.mark.parametrize("aug", AUGS)
def test_bev_aug_of_prior_points_and_polylines(sample: Sample, aug: BevAug) -> None:
    rng = np.random.default_rng(0)
    prior = np.concatenate([rng.uniform(-50, 50, (200, 3)), rng.normal(size=(200, 5))], 1).astype(np.float32)
    moved = augment_points(prior, aug)
    np.testing.assert_allclose(moved[:, :3], prior[:, :3] @ aug.linear().T.astype(np.float32), atol=1e-4)
    np.testing.assert_array_equal(moved[:, 3:], prior[:, 3:])
    # Composing two rotations is the rotation by the sum.
    twice = augment_points(augment_points(prior, BevAug(0.3)), BevAug(0.5))
    np.testing.assert_allclose(twice, augment_points(prior, BevAug(0.8)), atol=1e-4)
    assert sample.map_polylines is not None
    lines = augment_polylines(sample.map_polylines, aug)
    np.testing.assert_allclose(
        lines.points_m, sample.map_polylines.points_m @ aug.linear()[:2, :2].T, atol=1e-4
    )
    np.testing.assert_array_equal(lines.labels, sample.map_polylines.labels)


@pytest.mark.parametrize("aug", AUGS)
def test_bev_aug_folded_into_cameras_keeps_box_pixels(sample: Sample, aug: BevAug) -> None:
    with_prior = dataclasses.replace(sample, prior_points=np.zeros((4, 6), np.float32))
    image_augs = tuple(draw_image_aug(c.intrinsics, ImageAugConfig(64, 48)) for c in sample.cameras)
    plain = augment_sample_images(with_prior, image_augs)
    augmented = augment_sample_bev(plain, aug)
    assert plain.boxes is not None and augmented.boxes is not None and augmented.prior_points is not None
    np.testing.assert_allclose(augmented.aug_matrix, aug.matrix())
    for j, cam in enumerate(plain.cameras):
        k = cam.intrinsics.K
        pixels_before = project(k, np.linalg.inv(plain.aug_T_cam(j)), plain.boxes.corners_m().reshape(-1, 3))
        pixels_after = project(
            k, np.linalg.inv(augmented.aug_T_cam(j)), augmented.boxes.corners_m().reshape(-1, 3)
        )
        # Corners are compared as sets per box (a mirror permutes a box's corners).
        for b in range(len(plain.boxes)):
            e, g = pixels_before[8 * b : 8 * b + 8], pixels_after[8 * b : 8 * b + 8]
            d = np.linalg.norm(e[:, None, :] - g[None, :, :], axis=-1)
            assert d.min(axis=1).max() < 1e-5 * max(1.0, np.abs(e).max())
