"""LiDAR sweep projected into each camera as sparse depth (depth-supervision targets for LSS).

Notation:
    N: number of LiDAR points.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import numpy as np

from priormap.data.samples import SparseDepth
from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.typing import NDArrayF64

MIN_DEPTH_M = 1e-3


def project_to_camera(
    points_ego: NDArrayF64,
    intrinsics: PinholeIntrinsics,
    ego_T_cam: SE3,
    city_T_ego_lidar: SE3 | None = None,
    city_T_ego_cam: SE3 | None = None,
) -> SparseDepth:
    """Project LiDAR points into one camera, keeping those in front of it and inside the image.

    With both poses given, the points are motion-compensated as av2 does
    (`project_ego_to_img_motion_compensated`): ego at LiDAR time → city → ego at image time → camera.
    A point is kept when its camera-frame z (depth along the optical axis) exceeds `MIN_DEPTH_M` and its
    pixel (u, v) lies in [0, W) x [0, H).

    Args:
        points_ego: (N, 3) points in the ego frame at the LiDAR timestamp.
        intrinsics: the camera's intrinsics.
        ego_T_cam: the camera's pose in the ego frame.
        city_T_ego_lidar: ego pose at the LiDAR timestamp (optional, for motion compensation).
        city_T_ego_cam: ego pose at the image timestamp (optional, for motion compensation).

    Returns:
        The sparse depth of this camera.
    """
    points = np.asarray(points_ego, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidArgument("points_ego", f"expected shape (N, 3), got {points.shape}")
    points = points[np.all(np.isfinite(points), axis=1)]
    cam_T_ego = ego_T_cam.inverse()
    if city_T_ego_lidar is not None and city_T_ego_cam is not None:
        cam_T_ego = cam_T_ego @ city_T_ego_cam.inverse() @ city_T_ego_lidar
    points_cam = cam_T_ego.transform_points(points)
    depth = points_cam[:, 2]
    in_front = depth > MIN_DEPTH_M
    points_cam, depth = points_cam[in_front], depth[in_front]
    u = intrinsics.fx_px * points_cam[:, 0] / depth + intrinsics.cx_px
    v = intrinsics.fy_px * points_cam[:, 1] / depth + intrinsics.cy_px
    uv = np.stack([u, v], axis=1).astype(np.float32)
    # Bounds are tested on the float32 values the result stores, so no point rounds onto the edge.
    inside = (
        (uv[:, 0] >= 0)
        & (uv[:, 0] < intrinsics.width_px)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] < intrinsics.height_px)
    )
    return SparseDepth(
        uv_px=uv[inside],
        depth_m=depth[inside].astype(np.float32),
        width_px=intrinsics.width_px,
        height_px=intrinsics.height_px,
    )
