"""The instance bank carries boxes between frames with different poses and different BEV augmentations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from priormap.data.augment import BevAug, augment_boxes
from priormap.data.samples import Boxes3D
from priormap.geometry import SE3
from priormap_perception.model.anchors import COS_YAW, SIN_YAW, VX, VZ, H, W, X, Z
from priormap_perception.model.heads.detection import FrameContext, InstanceMemory, project_memory


def _boxes(
    center: list[list[float]], lwh: list[list[float]], yaw: list[float], vel: list[list[float]]
) -> Boxes3D:
    n = len(center)
    return Boxes3D(
        center_m=np.asarray(center, np.float64),
        size_lwh_m=np.asarray(lwh, np.float64),
        yaw_rad=np.asarray(yaw, np.float64),
        velocity_mps=np.asarray(vel, np.float64),
        velocity_valid=np.ones(n, bool),
        category=("REGULAR_VEHICLE",) * n,
        track_id=tuple(f"t{i}" for i in range(n)),
        num_interior_pts=np.zeros(n, np.int64),
    )


def _encode(boxes: Boxes3D) -> torch.Tensor:
    """(M, 11) anchors: x y z, log w l h, sin cos, vx vy vz."""
    lwh = boxes.size_lwh_m
    out = np.concatenate(
        [
            boxes.center_m,
            np.log(lwh[:, [1, 0, 2]]),
            np.sin(boxes.yaw_rad)[:, None],
            np.cos(boxes.yaw_rad)[:, None],
            boxes.velocity_mps,
        ],
        axis=1,
    )
    return torch.from_numpy(out)


def _in_ego(boxes_city: Boxes3D, city_T_ego: SE3) -> Boxes3D:
    """City-frame boxes (and velocities) in an ego frame."""
    ego_T_city = city_T_ego.inverse().as_matrix()
    r, t = ego_T_city[:3, :3], ego_T_city[:3, 3]
    heading = np.stack([np.cos(boxes_city.yaw_rad), np.sin(boxes_city.yaw_rad), np.zeros(len(boxes_city))], 1)
    heading = heading @ r.T
    return Boxes3D(
        center_m=boxes_city.center_m @ r.T + t,
        size_lwh_m=boxes_city.size_lwh_m,
        yaw_rad=np.arctan2(heading[:, 1], heading[:, 0]),
        velocity_mps=boxes_city.velocity_mps @ r.T,
        velocity_valid=boxes_city.velocity_valid,
        category=boxes_city.category,
        track_id=boxes_city.track_id,
        num_interior_pts=boxes_city.num_interior_pts,
    )


@pytest.mark.parametrize(
    ("prev_aug", "cur_aug"),
    [
        (BevAug(), BevAug()),
        (BevAug(0.3, 0.95, flip_x=True), BevAug(-0.2, 1.05, flip_y=True)),
        (BevAug(0.0, 1.05), BevAug(0.0, 0.95)),
    ],
)
def test_carried_box_equals_the_box_augmented_in_the_current_frame(prev_aug: BevAug, cur_aug: BevAug) -> None:
    dt = 0.5
    # two boxes in the city frame at t0; the first moves at 4 m/s along +y of the city
    city_t0 = _boxes(
        [[105.0, 52.0, 1.0], [90.0, 40.0, 0.8]],
        [[4.6, 1.9, 1.6], [1.0, 0.6, 1.7]],
        [math.pi / 2, -0.4],
        [[0.0, 4.0, 0.0], [0.0, 0.0, 0.0]],
    )
    city_t1 = _boxes(
        (city_t0.center_m + city_t0.velocity_mps * dt).tolist(),
        city_t0.size_lwh_m.tolist(),
        city_t0.yaw_rad.tolist(),
        city_t0.velocity_mps.tolist(),
    )
    city_T_prev = SE3.from_yaw(0.1, np.array([100.0, 50.0, 0.0]))
    city_T_cur = SE3.from_yaw(0.25, np.array([103.0, 51.0, 0.0]))
    prev_boxes = augment_boxes(_in_ego(city_t0, city_T_prev), prev_aug)
    want = augment_boxes(_in_ego(city_t1, city_T_cur), cur_aug)

    prev_aug_m = torch.from_numpy(prev_aug.matrix())
    memory = InstanceMemory(
        features=torch.zeros(1, 2, 4),
        anchors=_encode(prev_boxes)[None],
        confidence=torch.ones(1, 2),
        timestamps_ns=torch.tensor([1_000_000_000]),
        city_T_aug=torch.from_numpy(city_T_prev.as_matrix())[None] @ torch.linalg.inv(prev_aug_m)[None],
    )
    frame = FrameContext(
        timestamps_ns=torch.tensor([1_000_000_000 + int(dt * 1e9)]),
        city_T_ego=torch.from_numpy(city_T_cur.as_matrix())[None],
        aug_T_ego=torch.from_numpy(cur_aug.matrix())[None],
        continues=torch.tensor([True]),
    )
    got, valid = project_memory(memory, frame, max_interval_s=2.0)
    assert bool(valid[0])
    got = got[0]
    expected = _encode(want)
    torch.testing.assert_close(got[:, X : Z + 1], expected[:, X : Z + 1], atol=1e-9, rtol=0)
    torch.testing.assert_close(got[:, W : H + 1], expected[:, W : H + 1], atol=1e-9, rtol=0)
    torch.testing.assert_close(
        got[:, SIN_YAW : COS_YAW + 1], expected[:, SIN_YAW : COS_YAW + 1], atol=1e-9, rtol=0
    )
    torch.testing.assert_close(got[:, VX : VZ + 1], expected[:, VX : VZ + 1], atol=1e-9, rtol=0)


def test_stale_or_new_stream_is_not_carried() -> None:
    memory = InstanceMemory(
        features=torch.zeros(2, 1, 4),
        anchors=torch.zeros(2, 1, 11, dtype=torch.float64),
        confidence=torch.ones(2, 1),
        timestamps_ns=torch.tensor([0, 0]),
        city_T_aug=torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone(),
    )
    frame = FrameContext(
        timestamps_ns=torch.tensor([5_000_000_000, 100_000_000]),
        city_T_ego=torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone(),
        aug_T_ego=torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone(),
        continues=torch.tensor([True, False]),
    )
    _, valid = project_memory(memory, frame, max_interval_s=2.0)
    assert valid.tolist() == [False, False]  # 5 s gap; the second row starts a new stream
