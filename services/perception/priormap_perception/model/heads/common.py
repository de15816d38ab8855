"""Blocks shared by the sparse heads: Linear-ReLU-LN stacks, instance attention and the asymmetric FFN."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig, DecoderConfig
from priormap_perception.model.deform import Cameras, DeformableAggregation


def linear_relu_ln(dims: int, in_loops: int, out_loops: int, in_dims: int | None = None) -> nn.Sequential:
    """`out_loops` x (`in_loops` x (Linear, ReLU), LayerNorm), the first Linear reading `in_dims`."""
    layers: list[nn.Module] = []
    width = in_dims or dims
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(width, dims), nn.ReLU(inplace=True)]
            width = dims
        layers.append(nn.LayerNorm(dims))
    return nn.Sequential(*layers)


class InstanceAttention(nn.Module):
    """Multi-head attention between instances, optionally decoupled (SparseDrive `decouple_attn`).

    Decoupled: query and key are concat(feature, anchor embedding) (2E), the value is a 2E projection of the
    feature and the output is projected back to E, so position and content do not mix in the sum.
    Otherwise query/key are feature + embedding.
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float, decoupled: bool) -> None:
        super().__init__()
        self.decoupled = decoupled
        width = 2 * embed_dims if decoupled else embed_dims
        self.attn = nn.MultiheadAttention(width, num_heads, dropout=dropout, batch_first=True)
        self.fc_before = nn.Linear(embed_dims, width) if decoupled else nn.Identity()
        self.fc_after = nn.Linear(width, embed_dims) if decoupled else nn.Identity()
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        query: Tensor,
        query_embed: Tensor,
        key: Tensor,
        key_embed: Tensor,
        attn_mask: Tensor | None = None,
        key_padding: Tensor | None = None,
    ) -> Tensor:
        """(B, A, E) queries attend to (B, T, E) keys -> (B, A, E) residual-added queries.

        `attn_mask` (A, T) and `key_padding` (B, T) are bool, True where attention is not allowed.
        """
        if self.decoupled:
            q_in, k_in = torch.cat([query, query_embed], dim=-1), torch.cat([key, key_embed], dim=-1)
        else:
            q_in, k_in = query + query_embed, key + key_embed
        value = self.fc_before(key)
        out, _ = self.attn(
            q_in, k_in, value, attn_mask=attn_mask, key_padding_mask=key_padding, need_weights=False
        )
        updated: Tensor = query + self.dropout(self.fc_after(out))
        return updated


class AsymmetricFFN(nn.Module):
    """FFN from the concat(aggregated, instance) 2E features back to E, with a linear identity path.

    The input is layer-normed first (SparseDrive's `pre_norm`): the sampled half of the concat is not
    normalised anywhere else, and may be of quite another scale than the instance half.
    """

    def __init__(self, in_dims: int, embed_dims: int, ratio: int, dropout: float) -> None:
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_dims)
        self.layers = nn.Sequential(
            nn.Linear(in_dims, embed_dims * ratio),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(embed_dims * ratio, embed_dims),
            nn.Dropout(dropout),
        )
        self.identity = nn.Linear(in_dims, embed_dims) if in_dims != embed_dims else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        """(B, A, in) -> (B, A, E)."""
        x = self.pre_norm(x)
        out: Tensor = self.identity(x) + self.layers(x)
        return out


class DecoderLayer(nn.Module):
    """One sparse decoder layer up to the refinement, in DualViewMapDet order.

    [temporal cross-attention] -> [self-attention] -> norm -> BEV deformable aggregation -> norm
    -> PV deformable aggregation -> asymmetric FFN -> norm.
    """

    def __init__(
        self,
        config: DecoderConfig,
        grid: BevGridConfig,
        num_bev_points: int,
        num_pv_points: int,
        num_levels: int,
        temporal: bool,
        self_attention: bool,
        decoupled: bool,
    ) -> None:
        super().__init__()
        e = config.embed_dims
        self.temporal_attn = (
            InstanceAttention(e, config.num_heads, config.dropout, decoupled) if temporal else None
        )
        self.self_attn = (
            InstanceAttention(e, config.num_heads, config.dropout, decoupled) if self_attention else None
        )
        self.norm_attn = nn.LayerNorm(e) if self_attention else None
        self.bev_agg = DeformableAggregation(
            e, config.num_groups, num_bev_points, 1, "bev", config.attn_drop, grid=grid
        )
        self.norm_bev = nn.LayerNorm(e)
        self.pv_agg = DeformableAggregation(
            e, config.num_groups, num_pv_points, num_levels, "pv", config.attn_drop
        )
        self.ffn = AsymmetricFFN(2 * e, e, config.ffn_ratio, config.dropout)
        self.norm_ffn = nn.LayerNorm(e)

    def forward(
        self,
        x: Tensor,
        embed: Tensor,
        points_bev: Tensor,
        points_pv: Tensor,
        bev: Tensor,
        pv: Sequence[Tensor],
        cameras: Cameras,
        memory: tuple[Tensor, Tensor, Tensor] | None,
        attn_mask: Tensor | None = None,
        key_padding: Tensor | None = None,
    ) -> Tensor:
        """Update instance features.

        Args:
            x: (B, A, E) instance features.
            embed: (B, A, E) anchor embeddings.
            points_bev: (B, A, Pb, 3) BEV key points in the ego frame.
            points_pv: (B, A, Pp, 3) PV key points in the ego frame.
            bev: (B, E, S, S) fused BEV.
            pv: L maps (B, N, E, h, w).
            cameras: calibration of the PV maps' cameras.
            memory: (features (B, T, E), embeddings (B, T, E), valid (B,)) of the temporal instances, or None.
            attn_mask: (A, A) bool self-attention mask (True: blocked), e.g. to hide denoising queries.
            key_padding: (B, A) bool, True for instances no query may attend to.

        Returns:
            (B, A, E).
        """
        if self.temporal_attn is not None and memory is not None:
            mem_x, mem_embed, valid = memory
            updated = self.temporal_attn(x, embed, mem_x, mem_embed)
            x = torch.where(valid[:, None, None], updated, x)  # rows without memory are unchanged
        if self.self_attn is not None and self.norm_attn is not None:
            x = self.norm_attn(self.self_attn(x, embed, x, embed, attn_mask, key_padding))
        x = self.norm_bev(x + self.bev_agg(x, embed, points_bev, [bev[:, None]]))
        sampled = self.pv_agg(x, embed, points_pv, pv, cameras)
        out: Tensor = self.norm_ffn(self.ffn(torch.cat([sampled, x], dim=-1)))
        return out
