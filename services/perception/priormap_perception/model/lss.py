"""Lift-splat: per-pixel depth distributions lift camera features into a frustum that is pooled onto the BEV.

Notation:
    B: batch size; N: cameras; D: depth bins; h, w: feature-map size at the LSS stride;
    C: camera BEV channels; S: BEV cells per side (rows index y, columns index x).

The pooling never builds the (B, N, D, h, w, C) frustum: a `PoolPlan` lists, for every frustum point that
lands in the grid, its BEV cell, its depth-probability index and its feature index (they depend only on
geometry, so a caller with fixed calibration can reuse a plan), and `splat` accumulates
`depth[ranks_depth] * feature[ranks_feat]` into `bev[ranks_bev]` in bounded chunks.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig, LSSConfig


@dataclass(frozen=True, eq=False)
class PoolPlan:
    """Which frustum points land in which BEV cell (all (K,) int64).

    Attributes:
        ranks_bev: flat cell index b * S * S + row * S + col.
        ranks_depth: flat index into the (B, N, D, h, w) depth probabilities.
        ranks_feat: flat index into the (B, N, h, w) context features.
        batch_size: B.
    """

    ranks_bev: Tensor
    ranks_depth: Tensor
    ranks_feat: Tensor
    batch_size: int


class DepthNet(nn.Module):
    """Camera-aware depth and context net (BEVDepth-style: an MLP of the calibration gates the features)."""

    def __init__(self, in_channels: int, config: LSSConfig) -> None:
        super().__init__()
        mid = config.mid_channels
        self.reduce = nn.Sequential(
            nn.Conv2d(in_channels, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True)
        )
        self.camera_mlp = nn.Sequential(nn.Linear(16, mid), nn.ReLU(inplace=True), nn.Linear(mid, mid))
        self.body = nn.Sequential(
            nn.Conv2d(mid, mid, 3, padding=1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True)
        )
        self.depth = nn.Conv2d(mid, config.num_bins, 1)
        self.context = nn.Conv2d(mid, config.channels, 1)

    def forward(self, x: Tensor, camera: Tensor) -> tuple[Tensor, Tensor]:
        """(BN, Cin, h, w), (BN, 16) calibration -> depth logits (BN, D, h, w), context (BN, C, h, w)."""
        y = self.reduce(x)
        gate = torch.sigmoid(self.camera_mlp(camera))[:, :, None, None]  # (BN, mid, 1, 1)
        y = self.body(y * gate)
        return self.depth(y), self.context(y)


def camera_descriptor(intrinsics: Tensor, ego_T_cam: Tensor, image_hw: tuple[int, int]) -> Tensor:
    """(B, N, 16) per-camera input of the depth net: normalised fx, fy, cx, cy and the 3x4 pose."""
    h, w = image_hw
    k = torch.stack(
        [
            intrinsics[..., 0, 0] / w,
            intrinsics[..., 1, 1] / h,
            intrinsics[..., 0, 2] / w,
            intrinsics[..., 1, 2] / h,
        ],
        dim=-1,
    )  # (B, N, 4)
    pose = ego_T_cam[..., :3, :].flatten(-2) / torch.tensor(
        [1.0] * 3 + [10.0] + [1.0] * 3 + [10.0] + [1.0] * 3 + [10.0], device=ego_T_cam.device
    )  # (B, N, 12)
    return torch.cat([k, pose], dim=-1)


class LiftSplat(nn.Module):
    """Camera features at one FPN level -> camera BEV (B, C, S, S) and depth probabilities."""

    def __init__(
        self, in_channels: int, config: LSSConfig, grid: BevGridConfig, image_hw: tuple[int, int]
    ) -> None:
        super().__init__()
        self.config = config
        self.grid = grid
        self.image_hw = image_hw
        self.depth_net = DepthNet(in_channels, config)
        lo, _, step = config.depth_range_m
        # Bin i is labelled for depths in [lo + i step, lo + (i + 1) step) (`depth_targets`), so its
        # frustum points sit at the bin's centre.
        centres = lo + step * (torch.arange(config.num_bins, dtype=torch.float32) + 0.5)
        self.register_buffer("depth_bins_m", centres, persistent=False)
        h, w = image_hw[0] // config.stride, image_hw[1] // config.stride
        v = (torch.arange(h, dtype=torch.float32) + 0.5) * config.stride
        u = (torch.arange(w, dtype=torch.float32) + 0.5) * config.stride
        self.register_buffer(
            "pixel_uv", torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1), persistent=False
        )  # (h, w, 2)

    depth_bins_m: Tensor
    pixel_uv: Tensor

    def geometry(self, intrinsics: Tensor, ego_T_cam: Tensor) -> Tensor:
        """(B, N, D, h, w, 3) ego-frame position of every frustum point."""
        d = self.depth_bins_m[:, None, None, None]  # (D, 1, 1, 1)
        uv1 = F.pad(self.pixel_uv, (0, 1), value=1.0)  # (h, w, 3)
        points_img = uv1[None] * d  # (D, h, w, 3): (u d, v d, d)
        cam_T_img = torch.linalg.inv(intrinsics.float())  # (B, N, 3, 3)
        ego_T_img = ego_T_cam[..., :3, :3].float() @ cam_T_img  # (B, N, 3, 3)
        points = torch.einsum("bnij,dhwj->bndhwi", ego_T_img, points_img)  # (B, N, D, h, w, 3)
        return points + ego_T_cam[:, :, None, None, None, :3, 3].float()

    @torch.no_grad()
    def plan(self, intrinsics: Tensor, ego_T_cam: Tensor) -> PoolPlan:
        """The pooling plan for one batch's calibration (geometry only; no gradients)."""
        points = self.geometry(intrinsics, ego_T_cam)  # (B, N, D, h, w, 3)
        B, N, D, h, w, _ = points.shape
        g = self.grid
        cell_x, cell_y = g.cell_m
        col = torch.floor((points[..., 0] - g.x_range_m[0]) / cell_x).long()
        row = torch.floor((points[..., 1] - g.y_range_m[0]) / cell_y).long()
        z = points[..., 2]
        keep = (
            (col >= 0)
            & (col < g.size)
            & (row >= 0)
            & (row < g.size)
            & (z >= g.z_range_m[0])
            & (z < g.z_range_m[1])
        )
        ranks_depth = torch.nonzero(keep.flatten(), as_tuple=True)[0]  # (K,)
        b = ranks_depth // (N * D * h * w)
        n = (ranks_depth // (D * h * w)) % N
        pix = ranks_depth % (h * w)
        ranks_feat = (b * N + n) * (h * w) + pix
        ranks_bev = b * g.size * g.size + row.flatten()[ranks_depth] * g.size + col.flatten()[ranks_depth]
        return PoolPlan(ranks_bev, ranks_depth, ranks_feat, B)

    def splat(self, plan: PoolPlan, depth: Tensor, context: Tensor) -> Tensor:
        """Sum depth x context into BEV cells: (B, N, D, h, w), (B, N, C, h, w) -> (B, C, S, S)."""
        B, _, C, _, _ = context.shape
        S = self.grid.size
        depth_flat = depth.flatten()  # (B N D h w,)
        feat_flat = context.permute(0, 1, 3, 4, 2).reshape(-1, C)  # (B N h w, C)
        bev = context.new_zeros(B * S * S, C)
        chunk = self.config.pool_chunk
        for start in range(0, plan.ranks_bev.numel(), chunk):
            end = start + chunk
            values = depth_flat[plan.ranks_depth[start:end], None] * feat_flat[plan.ranks_feat[start:end]]
            bev.index_add_(0, plan.ranks_bev[start:end], values)  # (B S S, C)
        return bev.view(B, S, S, C).permute(0, 3, 1, 2).contiguous()  # (B, C, S, S)

    def forward(
        self, features: Tensor, intrinsics: Tensor, ego_T_cam: Tensor, plan: PoolPlan | None = None
    ) -> tuple[Tensor, Tensor]:
        """Lift and splat.

        Args:
            features: (B, N, Cin, h, w) FPN features at the LSS stride.
            intrinsics: (B, N, 3, 3) of the network-input images.
            ego_T_cam: (B, N, 4, 4) camera-to-(augmented) ego.
            plan: a precomputed pooling plan for this calibration, or None to compute it.

        Returns:
            camera BEV (B, C, S, S) and depth probabilities (B, N, D, h, w).
        """
        B, N, _, h, w = features.shape
        camera = camera_descriptor(intrinsics, ego_T_cam, self.image_hw).flatten(0, 1)  # (BN, 16)
        depth_logits, context = self.depth_net(features.flatten(0, 1), camera.to(features.dtype))
        depth = depth_logits.float().softmax(dim=1).view(B, N, -1, h, w)  # (B, N, D, h, w)
        context = context.view(B, N, -1, h, w)  # (B, N, C, h, w)
        if plan is None:
            plan = self.plan(intrinsics, ego_T_cam)
        bev = self.splat(plan, depth.to(context.dtype), context)
        return bev, depth


def depth_targets(depth_m: Tensor, stride: int, config: LSSConfig) -> tuple[Tensor, Tensor]:
    """BEVDepth targets: the nearest LiDAR depth per stride x stride patch, as a bin index.

    Args:
        depth_m: (B, N, H, W) sparse depth, 0 where none.
        stride: LSS stride.
        config: the depth bins.

    Returns:
        bin index (B, N, h, w) int64 and a (B, N, h, w) bool mask of patches with a valid depth in range.
    """
    B, N, H, W = depth_m.shape
    d = depth_m.view(B, N, H // stride, stride, W // stride, stride)  # (B, N, h, s, w, s)
    d = torch.where(d > 0, d, torch.full_like(d, 1e5)).amin(dim=(3, 5))  # (B, N, h, w)
    lo, _, step = config.depth_range_m
    index = torch.floor((d - lo) / step).long()
    valid = (index >= 0) & (index < config.num_bins)
    return index.clamp(0, config.num_bins - 1), valid


def depth_loss(depth_probs: Tensor, depth_m: Tensor, config: LSSConfig) -> Tensor:
    """Binary cross-entropy of the depth distributions against one-hot LiDAR bins, on labelled patches.

    Args:
        depth_probs: (B, N, D, h, w) softmax depth.
        depth_m: (B, N, H, W) sparse LiDAR depth at input resolution.
        config: bins and weight.

    Returns:
        The weighted scalar loss (0 when no patch is labelled).
    """
    stride = depth_m.shape[-1] // depth_probs.shape[-1]
    index, valid = depth_targets(depth_m, stride, config)
    probs = depth_probs.float().permute(0, 1, 3, 4, 2)[valid]  # (K, D)
    if probs.shape[0] == 0:
        return depth_probs.sum() * 0.0
    target = F.one_hot(index[valid], config.num_bins).float()  # (K, D)
    loss = F.binary_cross_entropy(probs.clamp(1e-6, 1 - 1e-6), target, reduction="sum") / max(
        1, probs.shape[0]
    )
    return config.depth_loss_weight * loss
