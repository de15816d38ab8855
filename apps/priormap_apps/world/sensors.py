"""The Argoverse 2 sensor rig: ring-camera intrinsics and extrinsics, and the ray-cast LiDAR pattern.

The numbers are the AV2 devkit's sample calibration (the same rows as
`tests/fixtures/av2/logs/*/calibration/{intrinsics,egovehicle_SE3_sensor}.feather`; a test checks that they
agree). Intrinsics are scaled to the requested resolution; distortion is not modelled, so the written
k1..k3 are 0 and every image is an ideal pinhole image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.typing import NDArrayF64, NDArrayU8

RING_CAMERAS: tuple[str, ...] = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_rear_left",
    "ring_rear_right",
    "ring_side_left",
    "ring_side_right",
)

# Full-resolution AV2 landscape size; ring_front_center is portrait (width and height swapped).
AV2_LANDSCAPE_WIDTH_PX = 2048
AV2_LANDSCAPE_HEIGHT_PX = 1550

# sensor_name: (fx_px, fy_px, cx_px, cy_px, width_px, height_px) at full resolution.
_AV2_INTRINSICS: dict[str, tuple[float, float, float, float, int, int]] = {
    "ring_front_center": (1683.462551, 1683.462551, 773.461081, 1019.296219, 1550, 2048),
    "ring_front_left": (1685.292180, 1685.292180, 1020.812408, 774.239174, 2048, 1550),
    "ring_front_right": (1686.090418, 1686.090418, 1025.474889, 773.956413, 2048, 1550),
    "ring_rear_left": (1683.720402, 1683.720402, 1026.758990, 772.925227, 2048, 1550),
    "ring_rear_right": (1684.114168, 1684.114168, 1025.115646, 772.729182, 2048, 1550),
    "ring_side_left": (1689.245965, 1689.245965, 1022.074427, 773.345940, 2048, 1550),
    "ring_side_right": (1685.647834, 1685.647834, 1025.140270, 772.723155, 2048, 1550),
}

# sensor_name: (qw, qx, qy, qz, tx_m, ty_m, tz_m) of egovehicle_SE3_sensor.
AV2_EXTRINSICS: dict[str, tuple[float, float, float, float, float, float, float]] = {
    "ring_front_center": (0.504763, -0.498327, 0.498575, -0.498305, 1.632364, 0.006997, 1.396138),
    "ring_front_left": (0.632457, -0.671904, 0.282339, -0.262352, 1.542853, 0.203297, 1.389300),
    "ring_front_right": (0.265245, -0.276522, 0.671103, -0.634666, 1.553750, -0.190933, 1.392812),
    "ring_rear_left": (0.602411, -0.602267, -0.368802, 0.371968, 1.097169, 0.123184, 1.393026),
    "ring_rear_right": (-0.367343, 0.370986, 0.601828, -0.604343, 1.102601, -0.130140, 1.394671),
    "ring_side_left": (0.685344, -0.723616, -0.057780, 0.057830, 1.308568, 0.269739, 1.391975),
    "ring_side_right": (-0.052681, 0.057142, 0.724153, -0.685246, 1.311541, -0.271365, 1.390677),
    "up_lidar": (0.999991, 0.0, 0.0, -0.004246, 1.350180, 0.0, 1.640420),
    "down_lidar": (0.000548, -0.994918, 0.100686, -0.000411, 1.356958, -0.002935, 1.521540),
}

LIDAR_NAME = "up_lidar"
# Written to the extrinsics because av2's `Sweep.from_feather` reads it; all rays are cast from up_lidar.
DOWN_LIDAR_NAME = "down_lidar"


@dataclass(frozen=True)
class CameraModel:
    """One pinhole camera of the rig at the generated resolution.

    Attributes:
        name: AV2 sensor name, e.g. `ring_front_center`.
        intrinsics: pinhole intrinsics at the generated resolution (focal lengths are positive by
            construction of `PinholeIntrinsics`).
        ego_T_cam: pose of the camera (x right, y down, z forward) in the egovehicle frame.
    """

    name: str
    intrinsics: PinholeIntrinsics
    ego_T_cam: SE3

    def __post_init__(self) -> None:
        k = self.intrinsics
        if k.width_px < 8 or k.height_px < 8:
            raise InvalidArgument("width", f"camera {self.name} would be {k.width_px}x{k.height_px} px")

    def ray_directions(self) -> NDArrayF64:
        """Directions through every pixel centre in the camera frame, with z = 1, row-major.

        Returns:
            (H * W, 3) directions; a hit at ray parameter t has depth t along the optical axis.
        """
        k = self.intrinsics
        u = (np.arange(k.width_px, dtype=np.float64) + 0.5 - k.cx_px) / k.fx_px
        v = (np.arange(k.height_px, dtype=np.float64) + 0.5 - k.cy_px) / k.fy_px
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)


def landscape_height_px(width_px: int) -> int:
    """The AV2 aspect ratio's height for a landscape image `width_px` wide."""
    return max(1, round(width_px * AV2_LANDSCAPE_HEIGHT_PX / AV2_LANDSCAPE_WIDTH_PX))


def extrinsic(name: str) -> SE3:
    """`ego_T_sensor` of an AV2 sensor from the devkit calibration."""
    qw, qx, qy, qz, tx, ty, tz = AV2_EXTRINSICS[name]
    return SE3.from_quaternion(qw, qx, qy, qz, np.array([tx, ty, tz]), field_name=name)


def build_rig(width_px: int, height_px: int) -> tuple[CameraModel, ...]:
    """The 7 ring cameras with intrinsics scaled to `width_px` x `height_px` (landscape).

    The portrait ring_front_center gets `height_px` x `width_px`. Scaling multiplies fx, cx by the width
    ratio and fy, cy by the height ratio.

    Args:
        width_px: width of the landscape cameras.
        height_px: height of the landscape cameras.

    Returns:
        Cameras in `RING_CAMERAS` order.
    """
    if width_px < 8 or height_px < 8:
        raise InvalidArgument("width", f"image size {width_px}x{height_px} px is below 8 px")
    sx = width_px / AV2_LANDSCAPE_WIDTH_PX
    sy = height_px / AV2_LANDSCAPE_HEIGHT_PX
    cams = []
    for name in RING_CAMERAS:
        fx, fy, cx, cy, w, h = _AV2_INTRINSICS[name]
        portrait = w < h
        # For the portrait camera, its width corresponds to the landscape height and vice versa.
        sw, sh = (sy, sx) if portrait else (sx, sy)
        out_w, out_h = (height_px, width_px) if portrait else (width_px, height_px)
        intrinsics = PinholeIntrinsics(
            fx_px=fx * sw, fy_px=fy * sh, cx_px=cx * sw, cy_px=cy * sh, width_px=out_w, height_px=out_h
        )
        cams.append(CameraModel(name=name, intrinsics=intrinsics, ego_T_cam=extrinsic(name)))
    return tuple(cams)


@dataclass(frozen=True)
class LidarModel:
    """A spinning LiDAR: `num_beams` elevations x `num_azimuths` azimuths, hits within `max_range_m`.

    Attributes:
        num_beams: number of lasers (AV2 has two stacked 32-beam units: 64 `laser_number`s).
        num_azimuths: firings per revolution.
        min_elevation_deg: lowest beam.
        max_elevation_deg: highest beam.
        max_range_m: farthest return.
        min_range_m: nearest return.
    """

    num_beams: int = 64
    num_azimuths: int = 1024
    min_elevation_deg: float = -25.0
    max_elevation_deg: float = 15.0
    max_range_m: float = 100.0
    min_range_m: float = 0.5

    def __post_init__(self) -> None:
        if not 1 <= self.num_beams <= 256:
            raise InvalidArgument("lidar_beams", f"must be in [1, 256], got {self.num_beams}")
        if self.num_azimuths < 8:
            raise InvalidArgument("lidar_azimuths", f"must be >= 8, got {self.num_azimuths}")

    def elevations_rad(self) -> NDArrayF64:
        """Beam elevations, denser near the horizon (as on real units)."""
        x = np.linspace(-1.0, 1.0, self.num_beams)
        # Cubic warp concentrates beams around the middle of the range.
        warped = 0.5 * (x + x**3) / 1.0
        lo, hi = self.min_elevation_deg, self.max_elevation_deg
        deg = lo + (warped + 1.0) * 0.5 * (hi - lo)
        return np.asarray(np.deg2rad(deg), dtype=np.float64)

    def ray_directions(self) -> tuple[NDArrayF64, NDArrayU8]:
        """Unit directions in the LiDAR frame and each ray's laser number.

        Returns:
            (num_beams * num_azimuths, 3) directions and (same,) uint8 laser numbers.
        """
        elev = self.elevations_rad()
        az = np.arange(self.num_azimuths, dtype=np.float64) * (2.0 * math.pi / self.num_azimuths)
        ee, aa = np.meshgrid(elev, az, indexing="ij")  # (beams, azimuths)
        dirs = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], axis=-1)
        laser = np.repeat(np.arange(self.num_beams, dtype=np.uint8), self.num_azimuths)
        return dirs.reshape(-1, 3), laser
