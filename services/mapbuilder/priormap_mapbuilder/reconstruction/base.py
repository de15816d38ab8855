"""The reconstruction interface every backend honours (Pi3X's output contract, per view).

Notation:
    V: views of a chunk (time-major, see `priormap_mapbuilder.drive.Chunk`).
    H, W: image size of one view (views may differ: AV2's front camera is portrait).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import PinholeIntrinsics
from priormap.typing import NDArrayF32, NDArrayF64
from priormap_mapbuilder.drive import Chunk


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """Per-view output of a backend for one chunk.

    Attributes:
        local_points_m: V arrays (H, W, 3) float32: the point of each pixel in its camera's frame (OpenCV
            axes, z forward), in the backend's own scale.
        confidence: V arrays (H, W) float32 in [0, 1] (Pi3X: sigmoid of the logit).
        world_T_cam_pred: (V, 4, 4) float64 predicted camera-to-world poses (OpenCV), in the same scale
            as the points; they give the metric scale only (docs/design.md §1.3).
    """

    local_points_m: tuple[NDArrayF32, ...]
    confidence: tuple[NDArrayF32, ...]
    world_T_cam_pred: NDArrayF64

    def __post_init__(self) -> None:
        v = len(self.local_points_m)
        if len(self.confidence) != v or self.world_T_cam_pred.shape != (v, 4, 4):
            raise InvalidArgument(
                "reconstruction", "points, confidences and poses disagree on the view count"
            )
        for i, (points, conf) in enumerate(zip(self.local_points_m, self.confidence, strict=True)):
            if points.ndim != 3 or points.shape[2] != 3 or conf.shape != points.shape[:2]:
                raise InvalidArgument(f"reconstruction.view[{i}]", f"shapes {points.shape} and {conf.shape}")
        if not np.all(np.isfinite(self.world_T_cam_pred)):
            raise InvalidArgument("reconstruction.world_T_cam_pred", "contains NaN or infinite values")


class ReconstructionBackend(Protocol):
    """A multi-view reconstruction method."""

    name: str

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        """Per-pixel local points, confidences and predicted poses of every view of `chunk`."""
        ...


def pixel_rays(intrinsics: PinholeIntrinsics) -> NDArrayF32:
    """(H, W, 3) rays `K^-1 [u + 0.5, v + 0.5, 1]` through pixel centres (z = 1)."""
    h, w = intrinsics.height_px, intrinsics.width_px
    u = (np.arange(w, dtype=np.float64) + 0.5 - intrinsics.cx_px) / intrinsics.fx_px
    v = (np.arange(h, dtype=np.float64) + 0.5 - intrinsics.cy_px) / intrinsics.fy_px
    uu, vv = np.meshgrid(u, v)  # (H, W) each
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1)  # (H, W, 3)
    return rays.astype(np.float32)


def backproject(depth_m: NDArrayF32, intrinsics: PinholeIntrinsics) -> NDArrayF32:
    """(H, W, 3) camera-frame points of an (H, W) depth map (depth along the optical axis)."""
    points: NDArrayF32 = pixel_rays(intrinsics) * depth_m[..., None]
    return points


def dataset_poses(chunk: Chunk) -> NDArrayF64:
    """(V, 4, 4) dataset camera-to-city poses of a chunk's views."""
    return np.stack([view.city_T_cam.as_matrix() for view in chunk.views])
