"""Training losses: SparseDrive detection and map losses on every decoder layer, plus the LSS depth loss.

Notation:
    B: batch size; A: box predictions; K: classes; Q: polyline predictions; Kp: points per polyline.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor

from priormap_perception.model.anchors import COS_YAW, SIN_YAW
from priormap_perception.model.bev_segmentation import segmentation_targets
from priormap_perception.model.config import DetectionHeadConfig, MapHeadConfig, ModelConfig
from priormap_perception.model.denoising import IGNORE
from priormap_perception.model.heads.detection import DetectionOutput
from priormap_perception.model.heads.mapping import MapOutput
from priormap_perception.model.lss import depth_loss
from priormap_perception.model.matching import (
    FOCAL_ALPHA,
    FOCAL_GAMMA,
    match_boxes,
    match_polylines,
    polyline_permutations,
)
from priormap_perception.model.model import ModelOutput
from priormap_perception.model.perspective import heatmap_targets
from priormap_perception.model.proposals import heatmap_targets as centre_heatmap_targets

BOX_REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True, eq=False)
class Targets:
    """Per-sample ground truth in the model's (augmented) ego frame.

    Attributes:
        boxes: B tensors (M_i, 10): x, y, z, log w, log l, log h, sin, cos, vx, vy.
        box_labels: B tensors (M_i,) int64.
        box_track_ids: B tensors (M_i,) int64 track keys (`priormap.data.dataset.track_key`).
        polylines: B tensors (P_i, Kp, 2) in metres.
        polyline_labels: B tensors (P_i,) int64.
        depth_m: (B, N, H, W) sparse LiDAR depth.
        heatmap: (B, N, K, h, w) perspective heatmap targets, or None where the config has no such head.
    """

    boxes: tuple[Tensor, ...]
    box_labels: tuple[Tensor, ...]
    box_track_ids: tuple[Tensor, ...]
    polylines: tuple[Tensor, ...]
    polyline_labels: tuple[Tensor, ...]
    depth_m: Tensor
    heatmap: Tensor | None = None

    @classmethod
    def from_batch(cls, batch: object, config: ModelConfig, device: torch.device | str = "cpu") -> Targets:
        """Targets of a `priormap.data.dataset.Batch` (boxes beyond the detection range are dropped)."""
        from priormap.data.dataset import Batch

        if not isinstance(batch, Batch):
            raise TypeError(f"expected a Batch, got {type(batch).__name__}")
        boxes, labels, tracks, lines, line_labels = [], [], [], [], []
        for i in range(batch.images.shape[0]):
            keep = batch.box_mask[i] & (batch.box_center_m[i, :, :2].norm(dim=-1) < config.detection.range_m)
            size = batch.box_size_lwh_m[i, keep].clamp(min=1e-3)
            yaw = batch.box_yaw_rad[i, keep]
            enc = torch.cat(
                [
                    batch.box_center_m[i, keep],
                    size[:, [1, 0, 2]].log(),
                    yaw.sin()[:, None],
                    yaw.cos()[:, None],
                    batch.box_velocity_mps[i, keep, :2],
                ],
                dim=-1,
            )  # (M, 10)
            boxes.append(enc.to(device))
            labels.append(batch.box_labels[i, keep].to(device))
            tracks.append(batch.box_track_ids[i, keep].to(device))
            pm = batch.polyline_mask[i]
            lines.append(batch.polylines_m[i, pm].to(device))
            line_labels.append(batch.polyline_labels[i, pm].to(device))
        heatmap = None
        if config.perspective.weight > 0:
            heatmap = heatmap_targets(
                boxes,
                labels,
                batch.intrinsics.to(device),
                batch.ego_T_cam.to(device),
                config.image_hw,
                config.detection.num_classes,
                config.perspective,
            )
        return cls(
            tuple(boxes),
            tuple(labels),
            tuple(tracks),
            tuple(lines),
            tuple(line_labels),
            batch.depth.to(device),
            heatmap,
        )


@dataclass(frozen=True, eq=False)
class LossBreakdown:
    """The total loss and its parts (summed over decoder layers).

    Attributes:
        total: the scalar to minimise.
        parts: name -> detached scalar.
    """

    total: Tensor
    parts: dict[str, Tensor]


def sigmoid_focal(logits: Tensor, target: Tensor) -> Tensor:
    """Elementwise sigmoid focal loss (alpha 0.25, gamma 2)."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha = FOCAL_ALPHA * target + (1 - FOCAL_ALPHA) * (1 - target)
    return alpha * (1 - p_t).pow(FOCAL_GAMMA) * ce


def varifocal(logits: Tensor, target: Tensor, alpha: float = 0.75, gamma: float = 2.0) -> Tensor:
    """Elementwise varifocal loss (VarifocalNet) of sigmoid `logits` against soft targets q in [0, 1].

    Positives (q > 0) cost q times the cross-entropy against q, so better-placed boxes weigh more;
    negatives cost the focal term alpha p^gamma (-log(1 - p)).
    """
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    weight = torch.where(target > 0, target, alpha * p.detach().pow(gamma))
    return weight * ce


def gaussian_focal(logits: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0) -> Tensor:
    """Elementwise Gaussian focal loss (CornerNet's; SparseDrive's yawness loss) of sigmoid `logits`.

    Positives (target 1) cost -log(p) (1 - p)^alpha; the rest cost -log(1 - p) p^alpha (1 - target)^gamma,
    so soft targets near 1 are penalised less. Computed from log-sigmoids for stability.
    """
    p = logits.sigmoid()
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    pos = target.eq(1.0).to(logits.dtype)
    positive = -log_p * (1 - p).pow(alpha) * pos
    negative = -log_not_p * p.pow(alpha) * (1 - target).pow(gamma) * (1 - pos)
    return positive + negative


def _mean_count(count: int, device: torch.device) -> float:
    """Positives averaged over DDP ranks (so every rank normalises alike), at least 1."""
    value = torch.tensor(float(count), device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(value)
        value = value / dist.get_world_size()
    return max(1.0, float(value))


def detection_loss(
    output: DetectionOutput, targets: Targets, config: DetectionHeadConfig
) -> dict[str, Tensor]:
    """Focal (varifocal: `cls_target`) classification, weighted L1 regression and quality losses, all layers.

    Quality as SparseDrive: centerness by sigmoid cross-entropy against exp(-|dxyz|), yawness by the
    Gaussian focal loss against 1[cos(pred yaw, gt yaw) > 0].
    """
    cls_sum = box_sum = quality_sum = output.final.boxes.new_zeros(())
    reg_w = torch.tensor(BOX_REG_WEIGHTS, device=output.final.boxes.device)
    for layer in output.layers:
        logits, boxes = layer.cls_logits.float(), layer.boxes.float()
        cls_target = torch.zeros_like(logits)
        pred_sel, gt_sel, batch_sel = [], [], []
        for b in range(logits.shape[0]):
            rows, cols = match_boxes(
                logits[b].detach(),
                boxes[b].detach(),
                targets.boxes[b],
                targets.box_labels[b],
                config.match_cls_weight,
                config.match_box_weight,
            )
            cls_target[b, rows, targets.box_labels[b][cols]] = _class_target(
                boxes[b, rows].detach(), targets.boxes[b][cols], config
            )
            pred_sel.append(boxes[b, rows])
            gt_sel.append(targets.boxes[b][cols])
            batch_sel.append((b, rows))
        num_pos = _mean_count(sum(len(r) for _, r in batch_sel), logits.device)
        cls_loss = varifocal if config.cls_target == "centerness" else sigmoid_focal
        cls_sum = cls_sum + config.cls_weight * cls_loss(logits, cls_target).sum() / num_pos
        pred = torch.cat(pred_sel)  # (Mt, 11)
        gt = torch.cat(gt_sel)  # (Mt, 10)
        if pred.shape[0] == 0:
            box_sum = box_sum + boxes.sum() * 0.0
            quality_sum = quality_sum + layer.quality.sum() * 0.0
            continue
        prob = torch.cat([logits[b, rows].detach().sigmoid().amax(-1) for b, rows in batch_sel])  # (Mt,)
        reg_mask = (prob > config.cls_threshold_to_reg).float()[:, None]
        box_sum = box_sum + config.box_weight * ((pred[:, :10] - gt).abs() * reg_w * reg_mask).sum() / num_pos
        quality = torch.cat([layer.quality[b, rows].float() for b, rows in batch_sel])  # (Mt, 2)
        centerness = torch.exp(-(pred[:, :3].detach() - gt[:, :3]).norm(dim=-1))
        cos_sim = F.cosine_similarity(pred[:, [SIN_YAW, COS_YAW]].detach(), gt[:, [SIN_YAW, COS_YAW]], dim=-1)
        yawness = (cos_sim > 0).float()
        quality_sum = (
            quality_sum
            + (
                F.binary_cross_entropy_with_logits(quality[:, 0], centerness, reduction="sum")
                + gaussian_focal(quality[:, 1], yawness).sum()
            )
            / num_pos
        )
    parts = {"det_cls": cls_sum, "det_box": box_sum, "det_quality": quality_sum}
    return parts | denoising_loss(output, config)


def _class_target(pred: Tensor, gt: Tensor, config: DetectionHeadConfig) -> Tensor | float:
    """Class target of matched queries: 1, or the centerness exp(-|dxyz|) of their boxes (`cls_target`)."""
    if config.cls_target == "one":
        return 1.0
    return torch.exp(-(pred[:, :3] - gt[:, :3]).norm(dim=-1)).clamp(min=1e-4)


def denoising_loss(output: DetectionOutput, config: DetectionHeadConfig) -> dict[str, Tensor]:
    """Focal classification and weighted L1 of the denoising queries over all layers (zero without them).

    Each query's target is fixed by construction (`denoising.make_denoising`, and `carry_denoising` for
    the layers after carried groups came in), so there is no matching: positives score their class and
    regress to their box, negatives score background, ignored queries and padding cost nothing. Both parts
    are normalised by the number of positives of the layer's targets.
    """
    zero = output.final.boxes.new_zeros(())
    first = output.dn if output.denoising else None
    later = output.dn_of_layer(1) if output.denoising else None
    # Every DDP rank joins both counts' all-reduces, also one whose batch had no box to copy.
    first_pos = _mean_count(0 if first is None else int(first.positive.sum()), zero.device)
    later_pos = _mean_count(0 if later is None else int(later.positive.sum()), zero.device)
    if first is None:
        return {"det_dn_cls": zero, "det_dn_box": zero}
    reg_w = torch.tensor(BOX_REG_WEIGHTS, device=zero.device)
    cls_sum = box_sum = zero
    for i, layer in enumerate(output.denoising):
        dn = output.dn_of_layer(i)
        assert dn is not None
        num_pos = first_pos if i == 0 else later_pos
        positive = dn.positive  # (B, Q)
        counted = (dn.labels != IGNORE).float()[..., None]  # (B, Q, 1)
        cls_target = torch.zeros_like(layer.cls_logits, dtype=torch.float32)  # (B, Q, K)
        cls_target[positive, dn.labels[positive]] = 1.0
        focal = sigmoid_focal(layer.cls_logits.float(), cls_target) * counted
        cls_sum = cls_sum + config.cls_weight * focal.sum() / num_pos
        error = (layer.boxes.float()[positive][:, :10] - dn.box_targets[positive]).abs() * reg_w
        box_sum = box_sum + config.box_weight * error.sum() / num_pos
    return {"det_dn_cls": cls_sum, "det_dn_box": box_sum}


def map_loss(output: MapOutput, targets: Targets, config: MapHeadConfig) -> dict[str, Tensor]:
    """Focal classification and permutation-aware smooth L1 on roi-normalised points, over all layers."""
    roi = torch.tensor(config.roi_m, device=output.final.points_m.device)

    def normalise(points: Tensor) -> Tensor:
        return (points + roi) / (2 * roi)  # [-roi, roi] -> [0, 1]

    perms = [polyline_permutations(normalise(p)) for p in targets.polylines]
    cls_sum = line_sum = output.final.points_m.new_zeros(())
    for layer in output.layers:
        logits, points = layer.cls_logits.float(), normalise(layer.points_m.float())
        cls_target = torch.zeros_like(logits)
        pred_sel, gt_sel = [], []
        for b in range(logits.shape[0]):
            gt_perm, gt_mask = perms[b]
            rows, cols, best = match_polylines(
                logits[b].detach(),
                points[b].detach(),
                gt_perm,
                gt_mask,
                targets.polyline_labels[b],
                config.cls_weight,
                config.line_weight,
            )
            cls_target[b, rows, targets.polyline_labels[b][cols]] = 1.0
            pred_sel.append(points[b, rows])
            gt_sel.append(gt_perm[cols, best])
        num_pos = _mean_count(sum(len(p) for p in pred_sel), logits.device)
        cls_sum = cls_sum + config.cls_weight * sigmoid_focal(logits, cls_target).sum() / num_pos
        pred, gt = torch.cat(pred_sel), torch.cat(gt_sel)  # (Pt, Kp, 2)
        if pred.shape[0] == 0:
            line_sum = line_sum + points.sum() * 0.0
            continue
        l1 = F.smooth_l1_loss(pred, gt, beta=config.line_beta, reduction="sum") / pred.shape[1]
        line_sum = line_sum + config.line_weight * l1 / num_pos
    return {"map_cls": cls_sum, "map_line": line_sum}


def bev_segmentation_loss(logits: Tensor, targets: Targets, config: ModelConfig) -> Tensor:
    """Weighted focal loss of the BEV map segmentation over the mapping region, per positive cell."""
    masks, region = segmentation_targets(
        targets.polylines,
        targets.polyline_labels,
        config.grid,
        config.mapping.roi_m,
        config.mapping.num_classes,
        config.bev_segmentation.half_width_cells,
    )
    focal = sigmoid_focal(logits.float(), masks) * region  # (B, C, S, S)
    num_pos = _mean_count(int((masks * region).sum()), logits.device)
    return config.bev_segmentation.weight * focal.sum() / num_pos


def perspective_loss(logits: Tensor, targets: Tensor, weight: float) -> Tensor:
    """Weighted Gaussian focal loss of perspective heatmap logits, normalised by the number of peaks."""
    num_peaks = _mean_count(int(targets.eq(1.0).sum()), logits.device)
    return weight * gaussian_focal(logits.float(), targets).sum() / num_peaks


def proposal_loss(logits: Tensor, targets: Targets, config: ModelConfig) -> Tensor:
    """Weighted Gaussian focal loss of the BEV centre heatmap (`proposals`), per box centre."""
    det = config.detection
    heat = centre_heatmap_targets(
        targets.boxes, targets.box_labels, config.grid, det.num_classes, det.proposal_min_sigma_cells
    ).to(logits.device)
    num_peaks = _mean_count(int(heat.eq(1.0).sum()), logits.device)
    return det.proposal_weight * gaussian_focal(logits.float(), heat).sum() / num_peaks


def total_loss(output: ModelOutput, targets: Targets, config: ModelConfig) -> LossBreakdown:
    """All losses of a forward pass; the map encoder learns only through these task losses.

    Raises:
        ValueError: the config has a perspective or BEV segmentation head but the output or the targets
            lack what it needs.
    """
    parts = {
        **detection_loss(output.detection, targets, config.detection),
        **map_loss(output.mapping, targets, config.mapping),
        "depth": depth_loss(output.depth_probs, targets.depth_m, config.lss),
    }
    if config.perspective.weight > 0:
        if output.heatmap_logits is None or targets.heatmap is None:
            raise ValueError("the config has a perspective head; the output and targets need its heatmap")
        parts["perspective"] = perspective_loss(
            output.heatmap_logits, targets.heatmap, config.perspective.weight
        )
    if config.detection.num_proposals > 0:
        if output.detection.proposal_logits is None:
            raise ValueError("the config places box proposals; the output needs their heatmap")
        parts["det_proposal"] = proposal_loss(output.detection.proposal_logits, targets, config)
    if config.bev_segmentation.weight > 0:
        if output.segmentation_logits is None:
            raise ValueError("the config has a BEV segmentation head; the output needs its logits")
        parts["bev_seg"] = bev_segmentation_loss(output.segmentation_logits, targets, config)
    total = torch.stack(list(parts.values())).sum()
    return LossBreakdown(total, {k: v.detach() for k, v in parts.items()})
