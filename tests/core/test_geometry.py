"""SE3: validation at construction, immutability, algebra, and round trips via matrices and quaternions;
the yaw/quaternion helpers and the pinhole intrinsics of the kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap.geometry import (
    SE3,
    PinholeIntrinsics,
    transform_points_f32,
    yaw_from_quaternions,
    yaw_to_quaternions,
)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _random_pose(rng: np.random.Generator) -> SE3:
    return SE3(_random_rotation(rng), rng.uniform(-100, 100, 3))


@pytest.mark.parametrize(
    ("rotation", "words"),
    [
        (np.diag([1.0, 1.0, -1.0]), "reflection"),
        (np.eye(3) * 1.01, "orthonormal"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.eye(2), "shape"),
    ],
)
def test_a_bad_rotation_is_refused_naming_its_field(rotation: np.ndarray, words: str) -> None:
    with pytest.raises(InvalidArgument) as err:
        SE3(rotation, np.zeros(3), "city_T_ego")
    assert err.value.field == "city_T_ego.rotation" and words in str(err.value)


def test_a_bad_translation_is_refused() -> None:
    for translation in (np.zeros(2), np.array([0.0, np.inf, 0.0])):
        with pytest.raises(InvalidArgument) as err:
            SE3(np.eye(3), translation)
        assert err.value.field == "pose.translation"


def test_a_transform_cannot_change_after_it_is_built() -> None:
    rotation, translation = np.eye(3), np.array([1.0, 2.0, 3.0])
    pose = SE3(rotation, translation)
    translation[0] = 99.0  # the caller's arrays are copied
    assert pose.translation[0] == 1.0
    with pytest.raises(ValueError):
        pose.translation[0] = 5.0  # and the transform's own are read-only


def test_compose_and_inverse_agree_with_applying_transforms_in_turn() -> None:
    rng = np.random.default_rng(0)
    a_T_b, b_T_c = _random_pose(rng), _random_pose(rng)
    points_c = rng.uniform(-50, 50, (20, 3))
    direct = (a_T_b @ b_T_c).transform_points(points_c)
    np.testing.assert_allclose(direct, a_T_b.transform_points(b_T_c.transform_points(points_c)), atol=1e-9)
    identity = a_T_b @ a_T_b.inverse()
    np.testing.assert_allclose(identity.as_matrix(), np.eye(4), atol=1e-12)


def test_matrix_round_trip_and_a_bad_last_row() -> None:
    pose = _random_pose(np.random.default_rng(1))
    back = SE3.from_matrix(pose.as_matrix())
    np.testing.assert_array_equal(back.rotation, pose.rotation)
    np.testing.assert_array_equal(back.translation, pose.translation)
    bad = pose.as_matrix()
    bad[3, 0] = 1.0
    with pytest.raises(InvalidArgument, match=r"\[0, 0, 0, 1\]"):
        SE3.from_matrix(bad)
    with pytest.raises(InvalidArgument):
        SE3.from_matrix(np.eye(3))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_quaternion_round_trip_in_every_branch(axis: int) -> None:
    rng = np.random.default_rng(axis)
    half_turn = np.eye(3)  # trace -1: the branches that divide by a diagonal element
    half_turn[[i for i in range(3) if i != axis], [i for i in range(3) if i != axis]] = -1.0
    for rotation in [half_turn, *(_random_rotation(rng) for _ in range(20))]:
        qw, qx, qy, qz = SE3(rotation, np.zeros(3)).as_quaternion()
        assert qw >= 0 and math.isclose(qw * qw + qx * qx + qy * qy + qz * qz, 1.0, rel_tol=1e-12)
        back = SE3.from_quaternion(qw, qx, qy, qz, np.zeros(3))
        np.testing.assert_allclose(back.rotation, rotation, atol=1e-12)


def test_yaw() -> None:
    for yaw in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert SE3.from_yaw(yaw, np.zeros(3)).yaw_rad == pytest.approx(yaw)


def test_float32_points_are_the_same_for_any_batch_and_close_to_float64() -> None:
    rng = np.random.default_rng(2)
    pose = _random_pose(rng)
    points = rng.uniform(-60, 60, (1001, 3)).astype(np.float32)
    whole = transform_points_f32(pose, points)
    parts = np.concatenate([transform_points_f32(pose, points[i : i + 7]) for i in range(0, len(points), 7)])
    np.testing.assert_array_equal(whole, parts)
    np.testing.assert_allclose(whole, pose.transform_points(points), rtol=0, atol=1e-4)
    with pytest.raises(InvalidArgument):
        pose.transform_points(points[:, :2])


def _documented_arithmetic(pose: SE3, points: np.ndarray) -> np.ndarray:
    """The transform's documented float64 arithmetic in elementwise numpy: the reference."""
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    r, t = pose.rotation, pose.translation
    ego = np.stack([((r[i, 0] * x + r[i, 1] * y) + r[i, 2] * z) + t[i] for i in range(3)], axis=1)
    return ego.astype(np.float32)


def test_float32_points_follow_the_documented_arithmetic_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    pose = _random_pose(rng)
    points = rng.uniform(-600, 600, (200_017, 3)).astype(np.float32)
    points[:5] = [[np.nan, 0, 0], [np.inf, 1, 2], [-np.inf, 0, 0], [1e30, -1e30, 3], [0, 0, 0]]
    expected = _documented_arithmetic(pose, points)
    got = transform_points_f32(pose, points)
    assert np.array_equal(got.view(np.uint32), expected.view(np.uint32))  # NaN payloads included
    in_place = points.copy()
    assert transform_points_f32(pose, in_place, out=in_place) is in_place
    assert np.array_equal(in_place.view(np.uint32), expected.view(np.uint32))
    strided = np.asfortranarray(points)  # a column-major input is read correctly
    assert np.array_equal(transform_points_f32(pose, strided).view(np.uint32), expected.view(np.uint32))
    assert transform_points_f32(pose, points[:0]).shape == (0, 3)


def test_float32_transform_refuses_other_dtypes_and_shapes_naming_the_argument() -> None:
    pose = _random_pose(np.random.default_rng(6))
    with pytest.raises(InvalidArgument) as err:
        transform_points_f32(pose, np.zeros((4, 3)))  # float64 would be rounded silently
    assert err.value.field == "points" and "float32" in str(err.value)
    with pytest.raises(InvalidArgument):
        transform_points_f32(pose, np.zeros((4, 2), np.float32))
    with pytest.raises(InvalidArgument) as err:
        transform_points_f32(pose, np.zeros((4, 3), np.float32), out=np.zeros((3, 4), np.float32).T)
    assert err.value.field == "out"


def test_yaw_quaternion_round_trip() -> None:
    yaw = np.linspace(-math.pi + 1e-9, math.pi, 101)
    quaternions = yaw_to_quaternions(yaw)
    assert quaternions.shape == (101, 4)
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(yaw_from_quaternions(quaternions), yaw, rtol=0, atol=1e-12)


def test_yaw_of_known_quaternions() -> None:
    quarter_turn = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # wxyz
    np.testing.assert_allclose(yaw_to_quaternions(np.array([math.pi / 2])), [quarter_turn], atol=1e-15)
    known = yaw_from_quaternions(np.array([[1.0, 0.0, 0.0, 0.0], quarter_turn, [0.0, 0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(known, [0.0, math.pi / 2, math.pi], atol=1e-12)


def test_yaw_of_any_rotation_is_the_heading_of_its_x_axis() -> None:
    rng = np.random.default_rng(3)
    quaternions = rng.normal(size=(50, 4))
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    headings = [SE3.from_quaternion(*q, np.zeros(3)).yaw_rad for q in quaternions]
    np.testing.assert_allclose(yaw_from_quaternions(quaternions), headings, atol=1e-9)


def test_pinhole_intrinsics_refuse_a_bad_focal_length_and_follow_a_resize_and_crop() -> None:
    with pytest.raises(InvalidArgument) as err:
        PinholeIntrinsics(fx_px=0.0, fy_px=100.0, cx_px=50.0, cy_px=40.0, width_px=100, height_px=80)
    assert err.value.field == "fx_px"
    intrinsics = PinholeIntrinsics(
        fx_px=100.0, fy_px=90.0, cx_px=50.0, cy_px=40.0, width_px=100, height_px=80
    )
    moved = intrinsics.resized_cropped(0.5, 2.0, crop_x_px=5, crop_y_px=10, width_px=40, height_px=100)
    point_cam = np.array([0.3, -0.2, 2.0])
    u, v, w = intrinsics.K @ point_cam
    u_moved, v_moved, w_moved = moved.K @ point_cam
    assert (u_moved / w_moved, v_moved / w_moved) == pytest.approx((u / w * 0.5 - 5, v / w * 2.0 - 10))
    assert (moved.width_px, moved.height_px) == (40, 100)
