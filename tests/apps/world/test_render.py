"""Ray caster and camera rig: culling never changes the result, geometry matches the real calibration."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap_apps.world.city import CityConfig, build_city
from priormap_apps.world.render import ImageCuller, raycast, tile_order
from priormap_apps.world.scene import BoxBuilder
from priormap_apps.world.sensors import AV2_EXTRINSICS, build_rig
from tests.support import FIXTURES

FIXTURE = FIXTURES / "av2" / "logs" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def test_rig_constants_match_the_devkit_calibration() -> None:
    intr = pd.read_feather(FIXTURE / "calibration" / "intrinsics.feather").set_index("sensor_name")
    extr = pd.read_feather(FIXTURE / "calibration" / "egovehicle_SE3_sensor.feather").set_index("sensor_name")
    for cam in build_rig(2048, 1550):
        row = intr.loc[cam.name]
        k = cam.intrinsics
        assert (k.width_px, k.height_px) == (int(row.width_px), int(row.height_px))
        assert np.allclose([k.fx_px, k.fy_px, k.cx_px, k.cy_px], [row.fx_px, row.fy_px, row.cx_px, row.cy_px])
    for name, values in AV2_EXTRINSICS.items():
        assert np.allclose(
            values, extr.loc[name, ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]].to_numpy(), atol=1e-6
        )
    small = {c.name: c.intrinsics for c in build_rig(320, 242)}
    assert (small["ring_front_center"].width_px, small["ring_front_center"].height_px) == (242, 320)
    with pytest.raises(InvalidArgument):
        build_rig(4, 4)


def test_box_hit_depth_is_exact() -> None:
    b = BoxBuilder()
    b.add((10.0, 0.0, 1.0), (2.0, 2.0, 2.0), 0.0, 0, 12, (1.0, 0.0, 0.0), 1, 1)
    boxes = b.build()
    origin = np.array([0.0, 0.0, 1.0])
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 0.05, 0.0], [1.0, 0.5, 0.0], [1.0, 0.0, -0.2]])
    hits = raycast(origin, dirs, boxes, 100.0)
    assert hits.t[0] == pytest.approx(9.0)
    assert hits.t[1] == pytest.approx(9.0)
    assert hits.box[2] == -1 and hits.kind[2] == 0  # misses everything (sky)
    assert hits.kind[3] == 1 and hits.t[3] == pytest.approx(5.0)  # ground at z = 0


def test_image_culling_equals_cone_culling() -> None:
    city = build_city(CityConfig(num_x_streets=3, num_y_streets=3), seed=3)
    st = city.y_streets[1]
    city_T_ego = SE3.from_yaw(0.3, np.array([city.x_streets[1].coord_m + 15.0, st.coord_m - 1.75, 0.0]))
    for cam in build_rig(96, 72):
        city_T_cam = city_T_ego @ cam.ego_T_cam
        order = tile_order(cam.intrinsics.height_px, cam.intrinsics.width_px)
        dirs = (cam.ray_directions() @ city_T_cam.rotation.T)[order]
        culler = ImageCuller(city_T_cam.rotation.T, city_T_cam.translation, cam.intrinsics)
        fast = raycast(city_T_cam.translation, dirs, city.boxes, 150.0, image=culler)
        slow = raycast(city_T_cam.translation, dirs, city.boxes, 150.0, group=1)
        assert np.array_equal(fast.box, slow.box), cam.name
        assert np.allclose(fast.t[np.isfinite(fast.t)], slow.t[np.isfinite(slow.t)])
        assert (fast.box >= 0).mean() > 0.05  # the view is not empty


def test_tile_order_is_a_permutation() -> None:
    order = tile_order(13, 21, 8)
    assert np.array_equal(np.sort(order), np.arange(13 * 21))
