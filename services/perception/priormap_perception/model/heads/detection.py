"""3D box head (Sparse4D/SparseDrive) with a temporal instance bank.

K-means anchors, decoupled attention, 7 fixed + 6 learnable key points, BEV-then-PV deformable aggregation
and per-layer refinement.

Notation:
    B: batch size; A: anchors; T: temporal instances; K: classes; E: embed dims; P: key points (13).
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from priormap_perception.model.anchors import BOX_DIMS, COS_YAW, SIN_YAW, VX, VZ, H, W, X, Z
from priormap_perception.model.config import BevGridConfig, DetectionHeadConfig
from priormap_perception.model.deform import Cameras
from priormap_perception.model.denoising import (
    DenoisingMemory,
    DenoisingQueries,
    carry_denoising,
    remember_denoising,
)
from priormap_perception.model.heads.common import DecoderLayer, linear_relu_ln
from priormap_perception.model.proposals import BoxProposals

PRIOR_PROB = 0.01


@dataclass(frozen=True, eq=False)
class DetectionLayerOutput:
    """Predictions of one decoder layer.

    Attributes:
        cls_logits: (B, A, K) class logits (sigmoid).
        boxes: (B, A, 11) refined anchors (see `anchors` for the layout).
        quality: (B, A, 2) centerness and yawness logits.
    """

    cls_logits: Tensor
    boxes: Tensor
    quality: Tensor

    def split(self, count: int) -> tuple[DetectionLayerOutput, DetectionLayerOutput]:
        """The first `count` instances and the rest."""
        parts = (self.cls_logits, self.boxes, self.quality)
        head = DetectionLayerOutput(*(t[:, :count] for t in parts))
        tail = DetectionLayerOutput(*(t[:, count:] for t in parts))
        return head, tail


@dataclass(frozen=True, eq=False)
class DetectionOutput:
    """All decoder layers (the loss uses each; inference the last).

    Attributes:
        layers: one output per decoder layer, for the normal anchors.
        denoising: one output per decoder layer for the denoising queries (training only, else empty).
        dn: the denoising queries the first layer's output answers, or None.
        dn_carried: the queries the later layers answer where carried groups came in after the first
            layer (temporal denoising), else None (then `dn` holds for every layer).
        proposal_logits: (B, K, S, S) centre heatmap logits where the head places proposals, else None.
    """

    layers: tuple[DetectionLayerOutput, ...]
    denoising: tuple[DetectionLayerOutput, ...] = ()
    dn: DenoisingQueries | None = None
    dn_carried: DenoisingQueries | None = None
    proposal_logits: Tensor | None = None

    def dn_of_layer(self, index: int) -> DenoisingQueries | None:
        """The denoising queries (with targets) that layer `index` answers."""
        if index > 0 and self.dn_carried is not None:
            return self.dn_carried
        return self.dn

    @property
    def final(self) -> DetectionLayerOutput:
        """The last layer."""
        return self.layers[-1]


@dataclass(frozen=True, eq=False)
class FrameContext:
    """What the instance bank needs to carry instances from the previous frame to this one.

    Attributes:
        timestamps_ns: (B,) int64.
        city_T_ego: (B, 4, 4) float64 physical ego poses.
        aug_T_ego: (B, 4, 4) BEV augmentation of this frame.
        continues: (B,) bool, True where the row continues the stream of the memory's row.
    """

    timestamps_ns: Tensor
    city_T_ego: Tensor
    aug_T_ego: Tensor
    continues: Tensor


@dataclass(frozen=True, eq=False)
class InstanceMemory:
    """Instances cached for the next frame (detached).

    Attributes:
        features: (B, T, E).
        anchors: (B, T, 11) in the frame's (augmented) ego frame.
        confidence: (B, T) temporally decayed max class probability.
        timestamps_ns: (B,) int64 frame times.
        city_T_aug: (B, 4, 4) float64 maps the frame's augmented ego frame to the city.
        dn: denoising groups carried to the next training frame, or None.
    """

    features: Tensor
    anchors: Tensor
    confidence: Tensor
    timestamps_ns: Tensor
    city_T_aug: Tensor
    dn: DenoisingMemory | None = None


class BoxEncoder(nn.Module):
    """Anchor embedding: separate MLPs for position, size, yaw and velocity, concatenated (decoupled)."""

    def __init__(self, embed_dims: int) -> None:
        super().__init__()
        dims = (
            embed_dims // 2,
            embed_dims // 8,
            embed_dims // 8,
            embed_dims - embed_dims // 2 - embed_dims // 4,
        )
        self.pos = linear_relu_ln(dims[0], 1, 4, in_dims=3)
        self.size = linear_relu_ln(dims[1], 1, 4, in_dims=3)
        self.yaw = linear_relu_ln(dims[2], 1, 4, in_dims=2)
        self.vel = linear_relu_ln(dims[3], 1, 4, in_dims=3)

    def forward(self, anchors: Tensor) -> Tensor:
        """(B, A, 11) -> (B, A, E)."""
        return torch.cat(
            [
                self.pos(anchors[..., X : Z + 1]),
                self.size(anchors[..., W : H + 1]),
                self.yaw(anchors[..., SIN_YAW : COS_YAW + 1]),
                self.vel(anchors[..., VX : VZ + 1]),
            ],
            dim=-1,
        )


class BoxKeyPoints(nn.Module):
    """7 fixed key points (centre, +-scale x size on each axis) plus learnable ones, in the ego frame."""

    def __init__(self, embed_dims: int, num_learnable: int, fixed_scale: float) -> None:
        super().__init__()
        s = fixed_scale
        fixed = [[0, 0, 0], [s, 0, 0], [-s, 0, 0], [0, s, 0], [0, -s, 0], [0, 0, s], [0, 0, -s]]
        self.register_buffer("fixed", torch.tensor(fixed, dtype=torch.float32), persistent=False)  # (7, 3)
        self.num_learnable = num_learnable
        self.learnable_fc = nn.Linear(embed_dims, num_learnable * 3) if num_learnable else None

    fixed: Tensor

    @property
    def num_points(self) -> int:
        """P."""
        return 7 + self.num_learnable

    def forward(self, anchors: Tensor, feature: Tensor) -> Tensor:
        """(B, A, 11), (B, A, E) -> (B, A, P, 3)."""
        B, A, _ = anchors.shape
        local = self.fixed[None, None].expand(B, A, -1, -1)  # (B, A, 7, 3), box units (l, w, h axes)
        if self.learnable_fc is not None:
            learned = torch.sigmoid(self.learnable_fc(feature)).view(B, A, self.num_learnable, 3) - 0.5
            local = torch.cat([local, learned], dim=2)  # (B, A, P, 3)
        size_wlh = anchors[..., W : H + 1].exp()  # (B, A, 3): w, l, h
        size_lwh = size_wlh[..., [1, 0, 2]]
        local = local * size_lwh[:, :, None]
        s, c = anchors[..., SIN_YAW, None], anchors[..., COS_YAW, None]  # (B, A, 1)
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return torch.stack([x, y, local[..., 2]], dim=-1) + anchors[:, :, None, X : Z + 1]


class BoxRefinement(nn.Module):
    """Refines the anchor (residual on x..cos yaw and velocity) and predicts class and quality logits."""

    def __init__(self, embed_dims: int, num_classes: int) -> None:
        super().__init__()
        self.reg = nn.Sequential(linear_relu_ln(embed_dims, 2, 2), nn.Linear(embed_dims, BOX_DIMS))
        self.cls = nn.Sequential(linear_relu_ln(embed_dims, 1, 2), nn.Linear(embed_dims, num_classes))
        self.quality = nn.Sequential(linear_relu_ln(embed_dims, 1, 2), nn.Linear(embed_dims, 2))
        bias = self.cls[-1].bias
        assert isinstance(bias, Tensor)  # the final Linear has a bias
        nn.init.constant_(bias, -math.log((1 - PRIOR_PROB) / PRIOR_PROB))

    def forward(self, x: Tensor, embed: Tensor, anchors: Tensor) -> DetectionLayerOutput:
        """(B, A, E), (B, A, E), (B, A, 11) -> refined boxes and logits."""
        boxes = anchors + self.reg(x + embed)
        return DetectionLayerOutput(self.cls(x), boxes, self.quality(x + embed))


def project_memory(
    memory: InstanceMemory, frame: FrameContext, max_interval_s: float, anchors: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Move cached anchors (or other boxes of the memory's frame) into the current ego frame.

    Boxes move with constant velocity.

    In training the two frames carry different BEV augmentations, so `cur_T_prev` is a similarity (and
    possibly a mirror), not a rigid motion: centres, velocities and headings go through its linear part,
    and sizes are multiplied by its isotropic scale |det|^(1/3).

    Args:
        memory: the previous frame's instances.
        frame: this frame.
        max_interval_s: older memory is not valid.
        anchors: (B, T', 11) boxes in the memory's frame to move instead of `memory.anchors`.

    Returns:
        anchors (B, T, 11) and valid (B,): the row continues its stream within `max_interval_s`.
    """
    dt = (frame.timestamps_ns - memory.timestamps_ns).double() * 1e-9  # (B,)
    valid = frame.continues & (dt > 0) & (dt <= max_interval_s)
    aug_T_city = frame.aug_T_ego.double() @ torch.linalg.inv(frame.city_T_ego.double())
    cur_T_prev = (aug_T_city @ memory.city_T_aug.double()).to(memory.anchors.dtype)  # (B, 4, 4)
    R, t = cur_T_prev[:, None, :3, :3], cur_T_prev[:, None, :3, 3]  # (B, 1, 3, 3), (B, 1, 3)
    a = memory.anchors if anchors is None else anchors
    centre = a[..., X : Z + 1] + a[..., VX : VZ + 1] * dt.to(a.dtype)[:, None, None]
    centre = (R @ centre[..., None])[..., 0] + t
    velocity = (R @ a[..., VX : VZ + 1, None])[..., 0]
    log_scale = torch.linalg.det(cur_T_prev[:, :3, :3].double()).abs().log() / 3.0  # (B,)
    log_size = a[..., W : H + 1] + log_scale.to(a.dtype)[:, None, None]
    heading = torch.stack([a[..., COS_YAW], a[..., SIN_YAW], torch.zeros_like(a[..., 0])], dim=-1)
    heading = (R @ heading[..., None])[..., 0]
    norm = heading[..., :2].norm(dim=-1).clamp(min=1e-6)
    out = torch.cat(
        [
            centre,
            log_size,
            (heading[..., 1] / norm)[..., None],
            (heading[..., 0] / norm)[..., None],
            velocity,
        ],
        dim=-1,
    )
    return out, valid


class DetectionHead(nn.Module):
    """Sparse box decoder over the fused BEV and the multi-scale image features."""

    def __init__(
        self, config: DetectionHeadConfig, grid: BevGridConfig, num_levels: int, anchors: Tensor
    ) -> None:
        super().__init__()
        self.config = config
        e = config.decoder.embed_dims
        if anchors.shape != (config.num_anchors, BOX_DIMS):
            raise ValueError(
                f"expected ({config.num_anchors}, {BOX_DIMS}) anchors, got {tuple(anchors.shape)}"
            )
        learnt = config.num_anchors - config.num_proposals  # the other slots are placed per frame
        self.anchors = nn.Parameter(anchors[:learnt].clone().float())
        self.proposals = None
        if config.num_proposals > 0:
            self.proposals = BoxProposals(e, config.num_classes, grid, config.num_proposals, config.range_m)
        self.anchor_encoder = BoxEncoder(e)
        self.key_points = BoxKeyPoints(e, config.num_learnable_points, config.fixed_point_scale)
        p = self.key_points.num_points
        temporal = config.num_temporal > 0
        self.layers = nn.ModuleList(
            DecoderLayer(
                config.decoder,
                grid,
                p,
                p,
                num_levels,
                temporal=temporal and i > 0,
                self_attention=i > 0,
                decoupled=True,
            )
            for i in range(config.decoder.num_layers)
        )
        self.refine = nn.ModuleList(
            BoxRefinement(e, config.num_classes) for _ in range(config.decoder.num_layers)
        )

    def forward(
        self,
        bev: Tensor,
        pv: Sequence[Tensor],
        cameras: Cameras,
        frame: FrameContext,
        memory: InstanceMemory | None,
        dn: DenoisingQueries | None = None,
    ) -> tuple[DetectionOutput, InstanceMemory]:
        """Decode boxes.

        Args:
            bev: (B, E, S, S) fused BEV.
            pv: L image feature maps (B, N, E, h, w).
            cameras: calibration of the images.
            frame: this frame's time and pose.
            memory: instances of the previous frame, or None at the start of every stream.
            dn: denoising queries (training), decoded beside the anchors but hidden from them.

        Returns:
            per-layer predictions and the memory for the next frame.
        """
        B = bev.shape[0]
        A, T, E = self.config.num_anchors, self.config.num_temporal, self.config.decoder.embed_dims
        anchors = self.anchors[None].expand(B, -1, -1)  # (B, A - P, 11)
        x = bev.new_zeros(B, anchors.shape[1], E)
        proposal_logits = None
        if self.proposals is not None:
            proposal_logits, placed, placed_x = self.proposals(bev)
            anchors = torch.cat([anchors, placed.to(anchors.dtype)], dim=1)  # (B, A, 11)
            x = torch.cat([x, placed_x.to(x.dtype)], dim=1)
        attn_mask = key_padding = None
        if dn is not None:
            anchors = torch.cat([anchors, dn.anchors.to(anchors.dtype)], dim=1)  # (B, A + Q, 11)
            x = torch.cat([x, x.new_zeros(B, dn.anchors.shape[1], E)], dim=1)
            attn_mask, key_padding = dn.attention_mask(A), dn.key_padding(A)
        mem: tuple[Tensor, Tensor, Tensor] | None = None
        mem_anchors = mem_valid = None
        if memory is not None and T > 0:
            mem_anchors, mem_valid = project_memory(memory, frame, self.config.max_time_interval_s)
            mem = (memory.features, self.anchor_encoder(mem_anchors), mem_valid)
        outputs, dn_outputs = [], []
        dn_carried: DenoisingQueries | None = None
        for i, (layer, refine) in enumerate(zip(self.layers, self.refine, strict=True)):
            embed = self.anchor_encoder(anchors)
            points = self.key_points(anchors, x)
            x = layer(
                x, embed, points, points, bev, pv, cameras, mem if i > 0 else None, attn_mask, key_padding
            )
            out, noised = refine(x, embed, anchors).split(A)
            outputs.append(out)
            dn_outputs.append(noised)
            anchors = torch.cat([out.boxes, noised.boxes], dim=1).detach()
            if i == 0 and mem is not None and mem_anchors is not None and mem_valid is not None:
                merged_x, merged_a = self._merge_memory(
                    x[:, :A], anchors[:, :A], out.cls_logits, memory, mem_anchors, mem_valid
                )
                x = torch.cat([merged_x, x[:, A:]], dim=1)
                anchors = torch.cat([merged_a, anchors[:, A:]], dim=1)
            if i == 0 and dn is not None and memory is not None and memory.dn is not None:
                dn_carried, dn_x, dn_a = self._carry_denoising(dn, memory, frame, x[:, A:], anchors[:, A:])
                x = torch.cat([x[:, :A], dn_x], dim=1)
                anchors = torch.cat([anchors[:, :A], dn_a], dim=1)
                key_padding = dn_carried.key_padding(A)
        final = outputs[-1]
        result = DetectionOutput(
            tuple(outputs), tuple(dn_outputs) if dn is not None else (), dn, dn_carried, proposal_logits
        )
        cache = self._cache(x[:, :A], final, memory, mem_valid, frame)
        if dn is not None:
            last = dn_carried if dn_carried is not None else dn
            cache = dataclasses.replace(cache, dn=remember_denoising(last, x[:, A:], dn_outputs[-1].boxes))
        return result, cache

    def _carry_denoising(
        self, dn: DenoisingQueries, memory: InstanceMemory, frame: FrameContext, x: Tensor, anchors: Tensor
    ) -> tuple[DenoisingQueries, Tensor, Tensor]:
        """The previous frame's carried denoising groups in place of the first fresh ones."""
        assert memory.dn is not None
        carried = memory.dn
        b, gt, slots, _ = carried.anchors.shape
        moved, valid = project_memory(
            memory, frame, self.config.max_time_interval_s, carried.anchors.reshape(b, gt * slots, -1)
        )
        return carry_denoising(
            dn,
            carried,
            moved.reshape(b, gt, slots, -1),
            valid,
            x,
            anchors,
            self.config.dn_noise_scale,
        )

    def _merge_memory(
        self,
        x: Tensor,
        anchors: Tensor,
        cls_logits: Tensor,
        memory: InstanceMemory | None,
        mem_anchors: Tensor,
        valid: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """Rows with memory: the T cached instances, then the A - T most confident current ones."""
        assert memory is not None
        A, T = self.config.num_anchors, self.config.num_temporal
        confidence = cls_logits.detach().sigmoid().amax(dim=-1)  # (B, A)
        order = confidence.argsort(dim=1, descending=True)
        keep = order[:, : A - T]
        top_x = x.gather(1, keep[..., None].expand(-1, -1, x.shape[-1]))
        top_a = anchors.gather(1, keep[..., None].expand(-1, -1, anchors.shape[-1]))
        merged_x = torch.cat([memory.features.to(x.dtype), top_x], dim=1)  # (B, A, E)
        merged_a = torch.cat([mem_anchors.to(anchors.dtype), top_a], dim=1)  # (B, A, 11)
        v = valid[:, None, None]
        return torch.where(v, merged_x, x), torch.where(v, merged_a, anchors)

    def _cache(
        self,
        x: Tensor,
        final: DetectionLayerOutput,
        memory: InstanceMemory | None,
        valid: Tensor | None,
        frame: FrameContext,
    ) -> InstanceMemory:
        """The T most confident final instances (cached ones keep a decayed confidence)."""
        T = max(1, self.config.num_temporal)
        confidence = final.cls_logits.detach().sigmoid().amax(dim=-1)  # (B, A)
        if memory is not None and valid is not None and self.config.num_temporal > 0:
            carried = torch.maximum(memory.confidence * self.config.confidence_decay, confidence[:, :T])
            confidence = torch.cat(
                [torch.where(valid[:, None], carried, confidence[:, :T]), confidence[:, T:]], 1
            )
        top = confidence.topk(T, dim=1).indices  # (B, T)
        feats = x.detach().gather(1, top[..., None].expand(-1, -1, x.shape[-1]))
        boxes = final.boxes.detach().gather(1, top[..., None].expand(-1, -1, BOX_DIMS))
        city_T_aug = frame.city_T_ego.double() @ torch.linalg.inv(frame.aug_T_ego.double())
        return InstanceMemory(feats, boxes, confidence.gather(1, top), frame.timestamps_ns, city_T_aug)
