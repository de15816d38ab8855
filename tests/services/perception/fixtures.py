"""In-memory batches for the perception tests.

A 7-camera ring, a few boxes, straight map lines, prior points.
"""

from __future__ import annotations

import math

import torch

from priormap.data.dataset import Batch
from priormap_apps.probes.boxes import ring_rig
from priormap_perception.model.config import ModelConfig

CAM_HEIGHT_M = 1.5


def ring_cameras(
    batch: int, num_cameras: int, image_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3, 3) intrinsics and (B, N, 4, 4) ego_T_cam of level cameras evenly spread in yaw."""
    k, poses = ring_rig(num_cameras, image_hw, CAM_HEIGHT_M)
    return k.expand(batch, -1, -1, -1).clone(), poses.expand(batch, -1, -1, -1).clone()


def ground_depth(batch: int, num_cameras: int, image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, N, H, W) sparse depth of a flat ground under level cameras (every other row below the horizon)."""
    h, w = image_hw
    f = w / 2.0
    depth = torch.zeros(batch, num_cameras, h, w)
    for v in range(h // 2 + 1, h, 2):
        depth[..., v, :] = CAM_HEIGHT_M * f / (v + 0.5 - h / 2.0)
    return depth


def make_batch(
    config: ModelConfig,
    batch: int = 2,
    seed: int = 0,
    prior: bool = True,
    prior_points: int = 400,
    log_ids: tuple[str, ...] | None = None,
    t0_ns: int = 10**18,
) -> Batch:
    """A synthetic `Batch` for `config` (boxes around the ego, two dividers and a crossing per sample)."""
    g = torch.Generator().manual_seed(seed)
    n = config.num_cameras
    h, w = config.image_hw
    intrinsics, ego_T_cam = ring_cameras(batch, n, (h, w))
    m = 4
    angle = torch.rand(batch, m, generator=g) * 2 * math.pi
    radius = 6 + torch.rand(batch, m, generator=g) * 20
    centre = torch.stack([radius * angle.cos(), radius * angle.sin(), torch.full_like(radius, 0.8)], dim=-1)
    size = torch.tensor([4.5, 1.9, 1.6]).expand(batch, m, 3).clone()
    yaw = (torch.rand(batch, m, generator=g) - 0.5) * 2 * math.pi
    labels = torch.randint(0, 3, (batch, m), generator=g)
    k = config.mapping.num_points
    xs = torch.linspace(-25, 25, k)
    lines = torch.zeros(batch, 3, k, 2)
    lines[:, 0, :, 0], lines[:, 0, :, 1] = xs, 3.5
    lines[:, 1, :, 0], lines[:, 1, :, 1] = xs, -3.5
    t = torch.linspace(0, 1, k)
    corners = torch.tensor([[8.0, -6.0], [12.0, -6.0], [12.0, 6.0], [8.0, 6.0], [8.0, -6.0]])
    seg = torch.clamp((t * 4).long(), max=3)
    frac = (t * 4 - seg)[:, None]
    lines[:, 2] = corners[seg] * (1 - frac) + corners[seg + 1] * frac
    lines[:, 2, -1] = lines[:, 2, 0]
    points = mask = None
    if prior:
        channels = 7 + (config.map_encoder.descriptor_dim if config.map_encoder is not None else 8)
        points = torch.rand(batch, prior_points, channels, generator=g)
        points[..., 0] = points[..., 0] * 80 - 40
        points[..., 1] = points[..., 1] * 80 - 40
        points[..., 2] = points[..., 2] * 2
        mask = torch.ones(batch, prior_points, dtype=torch.bool)
        mask[:, -prior_points // 4 :] = False
    logs = log_ids or tuple(f"log-{i}" for i in range(batch))
    return Batch(
        images=torch.randint(0, 256, (batch, n, 3, h, w), generator=g, dtype=torch.uint8),
        intrinsics=intrinsics,
        ego_T_cam=ego_T_cam,
        aug_T_ego=torch.eye(4).repeat(batch, 1, 1),
        city_T_ego=torch.eye(4, dtype=torch.float64).repeat(batch, 1, 1),
        timestamps_ns=torch.full((batch,), t0_ns, dtype=torch.int64),
        log_ids=logs,
        depth=ground_depth(batch, n, (h, w)),
        box_center_m=centre,
        box_size_lwh_m=size,
        box_yaw_rad=yaw,
        box_velocity_mps=torch.zeros(batch, m, 3),
        box_labels=labels,
        box_track_ids=torch.arange(m).expand(batch, m).clone(),
        box_mask=torch.ones(batch, m, dtype=torch.bool),
        polylines_m=lines,
        polyline_labels=torch.tensor([1, 1, 0]).expand(batch, 3).clone(),
        polyline_mask=torch.ones(batch, 3, dtype=torch.bool),
        prior_points=points,
        prior_mask=mask,
    )
