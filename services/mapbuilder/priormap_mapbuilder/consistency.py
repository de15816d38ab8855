"""Multi-view depth consistency: keep a pixel's point only where other views of the chunk see it too.

A reconstruction's depth maps are checked against each other, as multi-view stereo fusion does: the
point of pixel p in view i is projected into every neighbouring view j (the same camera a few timestamps
away, or another camera whose optical axis is close enough to overlap). It agrees with j when j's own
depth at the projected pixel is within `rel_depth` of the point's depth in j (and j is confident there).
A point that no neighbour confirms is a matching error rather than a surface: plane-sweep stereo on
weakly textured or distant pixels produces streaks of such points along the viewing rays. A point that is
occluded in every neighbour is dropped too, which costs a little completeness at depth edges.

Notation:
    V: views of a chunk; H, W: a view's size; N = H W.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI64
from priormap_mapbuilder.drive import Chunk
from priormap_mapbuilder.reconstruction.base import Reconstruction


@dataclass(frozen=True)
class ConsistencyConfig:
    """Which views check each other, and how closely they must agree.

    Attributes:
        min_views: keep a point confirmed by at least this many neighbours (0: no check).
        rel_depth: agreement tolerance, relative to the point's depth in the neighbour.
        max_dt: neighbours lie at most this many timestamps of the chunk away.
        max_axis_angle_deg: and have optical axes within this angle of the reference's.
        min_confidence: a neighbour's depth counts only where its confidence reaches this.
    """

    min_views: int = 1
    rel_depth: float = 0.05
    max_dt: int = 2
    max_axis_angle_deg: float = 65.0
    min_confidence: float = 0.5

    def __post_init__(self) -> None:
        if self.min_views < 0 or self.max_dt < 0:
            raise InvalidArgument("consistency", "min_views and max_dt must be >= 0")
        if not 0 < self.rel_depth < 1:
            raise InvalidArgument("consistency.rel_depth", f"must be in (0, 1), got {self.rel_depth}")
        if not 0 < self.max_axis_angle_deg <= 180:
            raise InvalidArgument("consistency.max_axis_angle_deg", "must be in (0, 180]")


def neighbours(chunk: Chunk, index: int, config: ConsistencyConfig) -> list[int]:
    """Indices of the views that check view `index` (never the view itself)."""
    cams = len(chunk.cameras)
    t, _ = divmod(index, cams)
    axis = chunk.views[index].city_T_cam.rotation[:, 2]
    cos_max = math.cos(math.radians(config.max_axis_angle_deg))
    return [
        j
        for j, view in enumerate(chunk.views)
        if j != index
        and abs(j // cams - t) <= config.max_dt
        and float(axis @ view.city_T_cam.rotation[:, 2]) > cos_max
    ]


def confirming_views(
    chunk: Chunk, recon: Reconstruction, alpha: float, config: ConsistencyConfig
) -> list[NDArrayI64]:
    """Per view, an (H, W) count of the neighbours that confirm each pixel's point.

    Args:
        chunk: the views with their dataset poses and intrinsics.
        recon: the backend's output for `chunk`.
        alpha: the chunk's metric scale (points are in the backend's scale until multiplied by it).
        config: the check.
    """
    depth = [p[..., 2].astype(np.float64) * alpha for p in recon.local_points_m]
    city: list[NDArrayF64] = [
        view.city_T_cam.transform_points(points.reshape(-1, 3).astype(np.float64) * alpha)
        for view, points in zip(chunk.views, recon.local_points_m, strict=True)
    ]
    counts: list[NDArrayI64] = []
    for i, view in enumerate(chunk.views):
        count = np.zeros(city[i].shape[0], np.int64)
        valid = np.isfinite(city[i]).all(axis=1) & (depth[i].reshape(-1) > 0)
        for j in neighbours(chunk, i, config):
            count += _agrees(city[i], valid, chunk, j, depth[j], recon.confidence[j], config)
        counts.append(count.reshape(view.size_hw))
    return counts


def _agrees(
    points_city: NDArrayF64,
    valid: NDArrayBool,
    chunk: Chunk,
    j: int,
    depth_j: NDArrayF64,
    confidence_j: NDArrayF32,
    config: ConsistencyConfig,
) -> NDArrayBool:
    """(N,) whether view j's depth map confirms each of the (N, 3) city points."""
    other = chunk.views[j]
    local = other.city_T_cam.inverse().transform_points(np.where(valid[:, None], points_city, 0.0))
    z = local[:, 2]
    k = other.intrinsics
    front = valid & (z > 1e-3)
    safe = np.where(front, z, 1.0)
    col = np.floor(k.fx_px * local[:, 0] / safe + k.cx_px)
    row = np.floor(k.fy_px * local[:, 1] / safe + k.cy_px)
    inside = front & (col >= 0) & (col < k.width_px) & (row >= 0) & (row < k.height_px)
    r, c = row[inside].astype(np.int64), col[inside].astype(np.int64)
    zi = z[inside]
    ok = (confidence_j[r, c] >= config.min_confidence) & (np.abs(depth_j[r, c] - zi) <= config.rel_depth * zi)
    out = np.zeros(points_city.shape[0], bool)
    out[np.flatnonzero(inside)[ok]] = True
    return out
