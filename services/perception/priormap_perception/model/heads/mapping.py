"""Vectorised map head (SparseDrive map branch): polyline anchors refined through BEV-then-PV aggregation.

Notation:
    B: batch size; Q: polyline anchors; K: points per polyline (20); E: embed dims; C: classes (3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig, MapHeadConfig
from priormap_perception.model.deform import Cameras, project_to_bev
from priormap_perception.model.heads.common import DecoderLayer, linear_relu_ln
from priormap_perception.model.heads.detection import PRIOR_PROB


@dataclass(frozen=True, eq=False)
class MapLayerOutput:
    """Predictions of one decoder layer.

    Attributes:
        cls_logits: (B, Q, C) class logits (sigmoid), classes in `MAP_CLASSES` order.
        points_m: (B, Q, K, 2) polyline vertices in the (augmented) ego frame.
    """

    cls_logits: Tensor
    points_m: Tensor


@dataclass(frozen=True, eq=False)
class MapOutput:
    """All decoder layers.

    Attributes:
        layers: one output per decoder layer.
    """

    layers: tuple[MapLayerOutput, ...]

    @property
    def final(self) -> MapLayerOutput:
        """The last layer."""
        return self.layers[-1]


class PolylineKeyPoints(nn.Module):
    """Learnable xy offsets around every polyline vertex; the PV points also span fixed heights."""

    def __init__(
        self,
        embed_dims: int,
        num_points: int,
        num_learnable: int,
        heights_m: Sequence[float],
        ground_m: float,
    ) -> None:
        super().__init__()
        self.num_points, self.num_learnable = num_points, num_learnable
        self.offset_fc = nn.Linear(embed_dims, num_points * num_learnable * 2)
        nn.init.zeros_(self.offset_fc.weight)
        nn.init.zeros_(self.offset_fc.bias)
        self.register_buffer("heights_m", torch.tensor([ground_m + h for h in heights_m]), persistent=False)

    heights_m: Tensor

    def forward(self, points_m: Tensor, feature: Tensor) -> tuple[Tensor, Tensor]:
        """(B, Q, K, 2), (B, Q, E) -> BEV points (B, Q, K Lp, 3) and PV points (B, Q, K Lp Z, 3)."""
        B, Q, K, _ = points_m.shape
        offsets = self.offset_fc(feature).view(B, Q, K, self.num_learnable, 2)  # (B, Q, K, Lp, 2)
        xy = (points_m[:, :, :, None] + offsets).flatten(2, 3)  # (B, Q, K Lp, 2)
        zero = xy.new_zeros(*xy.shape[:-1], 1)
        bev = torch.cat([xy, zero], dim=-1)  # (B, Q, K Lp, 3)
        z = self.heights_m.view(1, 1, 1, -1, 1).expand(B, Q, xy.shape[2], -1, 1)  # (B, Q, K Lp, Z, 1)
        pv = torch.cat([xy[:, :, :, None].expand(-1, -1, -1, z.shape[3], -1), z], dim=-1).flatten(2, 3)
        return bev, pv  # pv: (B, Q, K Lp Z, 3)


class VertexRefinement(nn.Module):
    """Offsets of every vertex from the fused BEV under that vertex (point-level, as MapTR's point queries).

    SparseDrive's refinement regresses all K vertices from the instance feature alone, into which the
    deformable aggregation has summed the samples of every vertex: what lies under vertex k reaches
    the regression only through that sum, so a layer can correct few vertices at once. Here each
    vertex also reads the BEV where it stands, and a shared MLP turns (that sample, the instance
    feature, the vertex's index) into its offset in metres. The last layer starts near zero, so the
    head starts as SparseDrive's.
    """

    def __init__(self, embed_dims: int, num_points: int, grid: BevGridConfig) -> None:
        super().__init__()
        self.grid = grid
        self.index_embed = nn.Parameter(torch.zeros(num_points, embed_dims))
        nn.init.normal_(self.index_embed, std=0.02)
        self.mlp = nn.Sequential(
            *linear_relu_ln(embed_dims, 1, 1, in_dims=2 * embed_dims), nn.Linear(embed_dims, 2)
        )
        last = cast(nn.Linear, self.mlp[-1])
        nn.init.normal_(last.weight, std=1e-4)  # near zero, yet every parameter gets a gradient at once
        nn.init.zeros_(last.bias)

    def forward(self, bev: Tensor, points_m: Tensor, feature: Tensor) -> Tensor:
        """(B, E, S, S), (B, Q, K, 2) vertices, (B, Q, E) instances -> (B, Q, K, 2) offsets in metres."""
        K = points_m.shape[2]
        uv, _ = project_to_bev(points_m, self.grid)  # (B, Q, 1, K, 2) in [0, 1]; outside reads zeros
        where = (uv[:, :, 0] * 2.0 - 1.0).to(bev.dtype)  # (B, Q, K, 2)
        local = F.grid_sample(bev, where, mode="bilinear", padding_mode="zeros", align_corners=False)
        local = local.permute(0, 2, 3, 1)  # (B, Q, K, E)
        context = feature[:, :, None].expand(-1, -1, K, -1) + self.index_embed.to(bev.dtype)
        out: Tensor = self.mlp(torch.cat([local, context], dim=-1))
        return out


class MapHead(nn.Module):
    """Sparse polyline decoder (no temporal memory, plain attention, as SparseDrive's map head)."""

    def __init__(self, config: MapHeadConfig, grid: BevGridConfig, num_levels: int, anchors: Tensor) -> None:
        super().__init__()
        self.config = config
        e = config.decoder.embed_dims
        if anchors.shape != (config.num_anchors, config.num_points, 2):
            raise ValueError(f"expected ({config.num_anchors}, {config.num_points}, 2) anchors")
        self.anchors = nn.Parameter(anchors.clone().float())
        self.instance_feature = nn.Parameter(torch.empty(config.num_anchors, e))
        nn.init.xavier_uniform_(self.instance_feature)
        self.register_buffer("roi_m", torch.tensor(config.roi_m, dtype=torch.float32), persistent=False)
        self.anchor_encoder = linear_relu_ln(e, 1, 2, in_dims=2 * config.num_points)
        self.key_points = PolylineKeyPoints(
            e, config.num_points, config.num_learnable_points, config.fixed_heights_m, config.ground_height_m
        )
        kl = config.num_points * config.num_learnable_points
        self.layers = nn.ModuleList(
            DecoderLayer(
                config.decoder,
                grid,
                kl,
                kl * len(config.fixed_heights_m),
                num_levels,
                temporal=False,
                self_attention=True,
                decoupled=False,
            )
            for _ in range(config.decoder.num_layers)
        )
        self.reg = nn.ModuleList(
            nn.Sequential(linear_relu_ln(e, 2, 2), nn.Linear(e, 2 * config.num_points))
            for _ in range(config.decoder.num_layers)
        )
        self.cls = nn.ModuleList(
            nn.Sequential(linear_relu_ln(e, 1, 2), nn.Linear(e, config.num_classes))
            for _ in range(config.decoder.num_layers)
        )
        self.vertex = (
            nn.ModuleList(
                VertexRefinement(e, config.num_points, grid) for _ in range(config.decoder.num_layers)
            )
            if config.vertex_refinement
            else None
        )
        for head in self.cls:
            bias = cast(nn.Sequential, head)[-1].bias
            assert isinstance(bias, Tensor)  # the final Linear has a bias
            nn.init.constant_(bias, -float(torch.log(torch.tensor((1 - PRIOR_PROB) / PRIOR_PROB))))

    roi_m: Tensor

    def forward(self, bev: Tensor, pv: Sequence[Tensor], cameras: Cameras) -> MapOutput:
        """(B, E, S, S) fused BEV and L maps (B, N, E, h, w) -> per-layer polylines."""
        B = bev.shape[0]
        points = self.anchors[None].expand(B, -1, -1, -1)  # (B, Q, K, 2)
        x = self.instance_feature[None].expand(B, -1, -1).to(bev.dtype)  # (B, Q, E)
        outputs = []
        for i, (layer, reg, cls) in enumerate(zip(self.layers, self.reg, self.cls, strict=True)):
            embed = self.anchor_encoder((points / self.roi_m).flatten(2))  # (B, Q, E)
            points_bev, points_pv = self.key_points(points, x)
            x = layer(x, embed, points_bev, points_pv, bev, pv, cameras, None)
            delta = reg(x + embed).view(B, -1, self.config.num_points, 2)  # metres, as SparseDrive's
            if self.vertex is not None:
                delta = delta + self.vertex[i](bev, points, x)
            refined = points + delta
            outputs.append(MapLayerOutput(cls(x), refined))
            points = refined.detach()
        return MapOutput(tuple(outputs))
