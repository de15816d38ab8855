"""Culling points by a view's ground footprint keeps every point the view's projection would keep."""

from __future__ import annotations

import math

import numpy as np
import pytest

from priormap.geometry import SE3, PinholeIntrinsics
from priormap_mapbuilder.changes import ViewDepth, _project
from priormap_mapbuilder.view_cull import PointCells, view_wedge

REACH_M = 30.0


def _camera(yaw: float, pitch: float, roll: float, at: tuple[float, float, float]) -> SE3:
    """cam_T_city of an OpenCV camera (x right, y down, z forward) looking along `yaw`, tilted."""
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    city_R_cam = np.stack([right, down, forward], axis=1)
    c, s = math.cos(pitch), math.sin(pitch)  # about the camera's x axis: + looks down
    tilt = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    c, s = math.cos(roll), math.sin(roll)
    spin = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return SE3(city_R_cam @ tilt @ spin, np.array(at)).inverse()


def _intrinsics(fx: float) -> PinholeIntrinsics:
    return PinholeIntrinsics(fx, fx, 96.0, 64.0, 192, 128)


def _in_square(xyz: np.ndarray, centre: np.ndarray, r: float) -> np.ndarray:
    x, y = xyz[:, 0], xyz[:, 1]
    return np.flatnonzero((x >= centre[0] - r) & (x < centre[0] + r) & (np.abs(y - centre[1]) <= r))


def _seen(view: ViewDepth, xyz: np.ndarray, idx: np.ndarray) -> set[int]:
    hit, _, _, _ = _project(view, xyz[idx], REACH_M)
    return set(idx[hit].tolist())


def test_a_forward_camera_sees_the_wedge_of_its_field_of_view() -> None:
    wedge = view_wedge(_camera(0.0, 0.0, 0.0, (0, 0, 1.5)), _intrinsics(96.0))
    assert wedge is not None
    first, span = wedge
    assert span == pytest.approx(math.pi / 2) and first == pytest.approx(-math.pi / 4)
    assert view_wedge(_camera(0.3, math.pi / 2, 0.0, (0, 0, 1.5)), _intrinsics(96.0)) is None  # down
    wide = view_wedge(_camera(0.3, 0.0, 0.0, (0, 0, 1.5)), _intrinsics(20.0))
    assert wide is not None and wide[1] == pytest.approx(2 * math.atan(96 / 20))
    # steep and wide: the corner rays point every way on the ground; such a view is not culled
    assert view_wedge(_camera(0.3, 1.2, 0.0, (0, 0, 1.5)), _intrinsics(40.0)) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_cull_keeps_every_point_a_view_projects(seed: int) -> None:
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-80, 80, (40_000, 2)), rng.uniform(-3, 12, 40_000)])
    cells = PointCells(xyz)
    depth = np.full((32, 48), 100.0, np.float32)  # every pixel has a depth: every point in view counts
    kept, reach = 0, 0
    for k in range(40):
        at = (*rng.uniform(-40, 40, 2), rng.uniform(0.5, 3.0))
        pitch = rng.uniform(-0.6, 0.6) if k % 10 else math.pi / 2  # some look straight down
        fx = rng.uniform(20.0, 200.0)  # some wide
        cam_T_city = _camera(rng.uniform(-math.pi, math.pi), pitch, rng.uniform(-0.3, 0.3), at)
        view = ViewDepth(cam_T_city, _intrinsics(fx), 4, depth)
        every = _in_square(xyz, cam_T_city.inverse().translation, REACH_M)
        culled = cells.in_view(cam_T_city, _intrinsics(fx), REACH_M)
        assert set(culled.tolist()) <= set(every.tolist())
        assert _seen(view, xyz, culled) == _seen(view, xyz, every)
        kept, reach = kept + len(culled), reach + len(every)
    assert kept < 0.6 * reach  # the cull does drop points: most views see a sector


def test_no_points_and_no_cells_in_reach() -> None:
    cam = _camera(0.0, 0.0, 0.0, (500, 500, 1.5))
    assert PointCells(np.zeros((0, 3))).in_view(cam, _intrinsics(96.0), REACH_M).size == 0
    far = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert PointCells(far).in_view(cam, _intrinsics(96.0), REACH_M).size == 0
