"""Deformable feature aggregation (Sparse4D/SparseDrive) in pure PyTorch, from the fused BEV or the images.

Notation:
    B: batch size; A: instances (anchors); P: key points per instance; N: cameras (1 for the BEV);
    L: feature levels (1 for the BEV); G: weight groups; E: embed dims (C / G channels per group);
    h, w: size of one feature level.

Every key point is projected into every camera; points behind a camera (depth <= 1 mm) or outside its image
(normalised coordinate not strictly inside (0, 1), as in the CUDA op) contribute nothing. Sampling is
bilinear (`grid_sample`, align_corners=False, which matches the op's `loc * W - 0.5` convention). The
weighted sum samples every camera of a level in one call and contracts cameras and points in one product,
so memory holds one level's (B, N, E, A, P) samples at a time.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig

MIN_DEPTH_M = 1e-3


@dataclass(frozen=True, eq=False)
class Cameras:
    """Calibration of the network-input images.

    Attributes:
        intrinsics: (B, N, 3, 3).
        ego_T_cam: (B, N, 4, 4) camera-to-(augmented) ego.
        image_hw: (H, W) of the network input.
    """

    intrinsics: Tensor
    ego_T_cam: Tensor
    image_hw: tuple[int, int]

    def img_T_ego(self) -> Tensor:  # noqa: N802  (dst_T_src frame name, docs/design.md §3)
        """(B, N, 3, 4) projection from the ego frame to pixels (homogeneous)."""
        cam_T_ego = torch.linalg.inv(self.ego_T_cam.float())  # (B, N, 4, 4)
        img_T_ego: Tensor = self.intrinsics.float() @ cam_T_ego[..., :3, :]
        return img_T_ego

    def descriptor(self) -> Tensor:
        """(B, N, 12) flattened 3x4 projection, scaled to O(1) for the camera embedding."""
        h, w = self.image_hw
        scale = torch.tensor([1.0 / w, 1.0 / h, 1.0], device=self.intrinsics.device)[:, None]  # (3, 1)
        return (self.img_T_ego() * scale).flatten(-2)


def project_to_images(points: Tensor, cameras: Cameras) -> tuple[Tensor, Tensor]:
    """Normalised image coordinates of ego-frame points.

    Args:
        points: (B, A, P, 3).
        cameras: the images.

    Returns:
        uv (B, A, N, P, 2) in [0, 1] image units and valid (B, A, N, P): in front and strictly inside.
    """
    img_T_ego = cameras.img_T_ego()  # (B, N, 3, 4)
    homo = F.pad(points.float(), (0, 1), value=1.0)  # (B, A, P, 4)
    pix = torch.einsum("bnij,bapj->banpi", img_T_ego, homo)  # (B, A, N, P, 3)
    depth = pix[..., 2]
    uv = pix[..., :2] / depth.clamp(min=MIN_DEPTH_M)[..., None]
    h, w = cameras.image_hw
    uv = uv / torch.tensor([w, h], device=uv.device, dtype=uv.dtype)
    valid = (depth > MIN_DEPTH_M) & (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv, valid


def project_to_bev(points: Tensor, grid: BevGridConfig) -> tuple[Tensor, Tensor]:
    """BEV coordinates of ego-frame points: (B, A, P, >=2) -> uv (B, A, 1, P, 2), valid (B, A, 1, P)."""
    lo = torch.tensor([grid.x_range_m[0], grid.y_range_m[0]], device=points.device)
    span = torch.tensor(
        [grid.x_range_m[1] - grid.x_range_m[0], grid.y_range_m[1] - grid.y_range_m[0]], device=points.device
    )
    uv = ((points[..., :2].float() - lo) / span)[:, :, None]  # (B, A, 1, P, 2): columns x, rows y
    valid = (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv, valid


def aggregate(features: Sequence[Tensor], uv: Tensor, valid: Tensor, weights: Tensor) -> Tensor:
    """Weighted bilinear samples summed over cameras, levels and points, per group.

    With several cameras only the valid (point, camera) pairs are sampled: a key point lies in one or
    two of seven images, so sampling every camera would do most of the work for nothing.

    Args:
        features: L maps, each (B, N, E, h_l, w_l).
        uv: (B, A, N, P, 2) normalised sampling locations.
        valid: (B, A, N, P) which samples count.
        weights: (B, A, N, L, P, G).

    Returns:
        (B, A, E).
    """
    if uv.shape[2] == 1:
        return _aggregate_dense(features, uv, valid, weights)
    return _aggregate_valid(features, uv, valid, weights)


def _aggregate_dense(features: Sequence[Tensor], uv: Tensor, valid: Tensor, weights: Tensor) -> Tensor:
    """`aggregate` sampling every (point, camera) pair, invalid ones with weight 0."""
    B, A, N, P, _ = uv.shape
    G = weights.shape[-1]
    E = features[0].shape[2]
    w_all = (weights * valid[:, :, :, None, :, None]).to(features[0].dtype)  # (B, A, N, L, P, G)
    w_all = w_all.permute(3, 0, 2, 5, 1, 4)  # (L, B, N, G, A, P)
    grid = (uv * 2.0 - 1.0).to(features[0].dtype).transpose(1, 2).flatten(0, 1)  # (B N, A, P, 2)
    out = features[0].new_zeros(B, G, E // G, A)
    for level, fmap in enumerate(features):
        # every camera of the level in one call, the cameras folded into the batch
        sampled = F.grid_sample(
            fmap.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B N, E, A, P)
        sampled = sampled.view(B, N, G, E // G, A, P)
        # a batched product over cameras and points: the weighted samples are never materialised
        out = out + torch.einsum("bngcap,bngap->bgca", sampled, w_all[level])  # (B, G, E/G, A)
    return out.flatten(1, 2).transpose(1, 2)  # (B, A, E)


def _aggregate_valid(features: Sequence[Tensor], uv: Tensor, valid: Tensor, weights: Tensor) -> Tensor:
    """`aggregate` sampling only the K valid (point, camera) pairs.

    The pairs are grouped by image (b, n) and padded to the most any image has, so each level is one
    `grid_sample` over B N images of at most K_max points; the weighted samples are added into their
    instances with `index_add`.
    """
    B, A, N = uv.shape[:3]
    G = weights.shape[-1]
    E = features[0].shape[2]
    dtype = features[0].dtype
    b, a, n, p = torch.nonzero(valid, as_tuple=True)  # (K,) each
    out = features[0].new_zeros(B * A, G, E // G)
    if b.numel() == 0:
        return out.view(B, A, E)
    image = b * N + n  # (K,)
    order = torch.argsort(image, stable=True)
    b, a, n, p, image = b[order], a[order], n[order], p[order], image[order]
    counts = torch.bincount(image, minlength=B * N)  # (B N,)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(image.numel(), device=image.device) - starts[image]  # (K,) place within its image
    grid = uv.new_full((B * N, int(counts.max()), 1, 2), -2.0)  # padding lies outside every image
    grid[image, slot, 0] = uv[b, a, n, p] * 2.0 - 1.0
    grid = grid.to(dtype)
    target = b * A + a  # (K,) instance of each pair
    for level, fmap in enumerate(features):
        sampled = F.grid_sample(
            fmap.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B N, E, K_max, 1)
        picked = sampled[image, :, slot, 0].view(-1, G, E // G)  # (K, G, E/G)
        w = weights[b, a, n, level, p].to(dtype)  # (K, G)
        out = out.index_add(0, target, (picked * w[..., None]).to(out.dtype))  # (B A, G, E/G)
    return out.view(B, A, E)


class DeformableAggregation(nn.Module):
    """Instance feature += project(aggregate(features at key points)), with learned per-point weights.

    mode "pv": the key points are projected into N cameras and sampled from L image levels, and a camera
    embedding (MLP of the 3x4 projection) is added per camera. mode "bev": one BEV map, x/y only.
    """

    def __init__(
        self,
        embed_dims: int,
        num_groups: int,
        num_points: int,
        num_levels: int,
        mode: Literal["pv", "bev"],
        attn_drop: float = 0.0,
        grid: BevGridConfig | None = None,
    ) -> None:
        super().__init__()
        if embed_dims % num_groups:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_groups {num_groups}")
        if mode == "bev" and grid is None:
            raise ValueError("the BEV mode needs the grid")
        self.mode = mode
        self.grid = grid
        self.num_groups = num_groups
        self.num_points = num_points
        self.num_levels = num_levels
        self.attn_drop = attn_drop
        self.camera_embed = (
            nn.Sequential(
                nn.Linear(12, embed_dims),
                nn.ReLU(inplace=True),
                nn.Linear(embed_dims, embed_dims),
                nn.LayerNorm(embed_dims),
            )
            if mode == "pv"
            else None
        )
        self.weights_fc = nn.Linear(embed_dims, num_groups * num_levels * num_points)
        nn.init.zeros_(self.weights_fc.weight)
        nn.init.zeros_(self.weights_fc.bias)
        self.output_proj = nn.Linear(embed_dims, embed_dims)

    def point_weights(self, feature: Tensor, cameras: Cameras | None) -> Tensor:
        """(B, A, E) -> (B, A, N, L, P, G), softmax over cameras x levels x points per group."""
        B, A, _ = feature.shape
        if self.camera_embed is not None and cameras is not None:
            feature = feature[:, :, None] + self.camera_embed(cameras.descriptor())[:, None]  # (B, A, N, E)
        else:
            feature = feature[:, :, None]  # (B, A, 1, E)
        N = feature.shape[2]
        logits = self.weights_fc(feature).view(B, A, N * self.num_levels * self.num_points, self.num_groups)
        weights = logits.float().softmax(dim=2)  # (B, A, N L P, G)
        if self.training and self.attn_drop > 0:
            keep = F.dropout(weights.new_ones(B, A, N * self.num_levels * self.num_points, 1), self.attn_drop)
            weights = weights * keep
        out: Tensor = weights.view(B, A, N, self.num_levels, self.num_points, self.num_groups)
        return out

    def forward(
        self,
        instance_feature: Tensor,
        anchor_embed: Tensor,
        key_points: Tensor,
        features: Sequence[Tensor],
        cameras: Cameras | None = None,
    ) -> Tensor:
        """Aggregate.

        Args:
            instance_feature: (B, A, E).
            anchor_embed: (B, A, E).
            key_points: (B, A, P, 3) in the ego frame.
            features: "pv": L maps (B, N, E, h, w); "bev": one map (B, 1, E, S, S).
            cameras: calibration ("pv" only).

        Returns:
            (B, A, E) the aggregated, projected features (the caller adds the residual).
        """
        if self.mode == "pv":
            if cameras is None:
                raise ValueError("the PV mode needs cameras")
            uv, valid = project_to_images(key_points, cameras)
        else:
            assert self.grid is not None  # checked in __init__
            uv, valid = project_to_bev(key_points, self.grid)
        weights = self.point_weights(instance_feature + anchor_embed, cameras)
        out: Tensor = self.output_proj(aggregate(features, uv, valid, weights))
        return out
