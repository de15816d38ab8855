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
import torch
from torch import Tensor

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayI64
from priormap_mapbuilder.drive import Chunk, ViewFrame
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
        device: torch device of the check.
    """

    min_views: int = 1
    rel_depth: float = 0.05
    max_dt: int = 2
    max_axis_angle_deg: float = 65.0
    min_confidence: float = 0.5
    device: str = "cpu"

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
    device = torch.device(config.device)
    points = [
        torch.from_numpy(np.ascontiguousarray(p, np.float32)).to(device).reshape(-1, 3) * alpha
        for p in recon.local_points_m
    ]  # V x (N, 3), each in its camera's frame, metres
    confidence = [
        torch.from_numpy(np.ascontiguousarray(c, np.float32)).to(device).reshape(-1) for c in recon.confidence
    ]
    poses = [view.city_T_cam.as_matrix() for view in chunk.views]
    counts: list[NDArrayI64] = []
    with torch.no_grad():
        for i, view in enumerate(chunk.views):
            valid = torch.isfinite(points[i]).all(dim=1) & (points[i][:, 2] > 0)
            ref = torch.where(valid[:, None], points[i], torch.zeros_like(points[i]))
            count = torch.zeros(ref.shape[0], dtype=torch.int64, device=device)
            for j in neighbours(chunk, i, config):
                j_T_i = torch.from_numpy(np.linalg.inv(poses[j]) @ poses[i]).to(device, torch.float32)
                count += _agrees(
                    ref @ j_T_i[:3, :3].T + j_T_i[:3, 3],
                    valid,
                    chunk.views[j],
                    points[j][:, 2],
                    confidence[j],
                    config,
                )
            counts.append(count.reshape(view.size_hw).cpu().numpy())
    return counts


def _agrees(
    local: Tensor,
    valid: Tensor,
    other: ViewFrame,
    depth: Tensor,
    confidence: Tensor,
    config: ConsistencyConfig,
) -> Tensor:
    """(N,) bool: whether view `other` confirms each of the (N, 3) points given in its camera frame.

    `depth` and `confidence` are the other view's maps, flattened to (H W,).
    """
    k = other.intrinsics
    z = local[:, 2]
    front = valid & (z > 1e-3)
    safe = torch.where(front, z, torch.ones_like(z))
    col = torch.floor(k.fx_px * local[:, 0] / safe + k.cx_px)
    row = torch.floor(k.fy_px * local[:, 1] / safe + k.cy_px)
    inside = front & (col >= 0) & (col < k.width_px) & (row >= 0) & (row < k.height_px)
    index = torch.where(inside, row * k.width_px + col, torch.zeros_like(col)).long()
    seen, sure = depth[index], confidence[index]
    return inside & (sure >= config.min_confidence) & ((seen - z).abs() <= config.rel_depth * z)
