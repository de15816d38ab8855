"""Top-k decoding of the heads' last layer into boxes and polylines (SparseDrive decoders, no NMS).

Outputs live in the model's ego frame (the physical ego frame at inference, where no augmentation is applied).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from priormap_perception.model.anchors import COS_YAW, SIN_YAW, VX, VZ, H, W, X, Z
from priormap_perception.model.heads.detection import DetectionOutput
from priormap_perception.model.heads.mapping import MapOutput


@dataclass(frozen=True, eq=False)
class Detections:
    """Boxes of one sample, best first.

    Attributes:
        center_m: (M, 3).
        size_lwh_m: (M, 3) length (along the heading), width, height.
        yaw_rad: (M,).
        velocity_mps: (M, 3).
        score: (M,) class probability x centerness.
        label: (M,) index into `priormap.data.dataset.DETECTION_CLASSES`.
    """

    center_m: Tensor
    size_lwh_m: Tensor
    yaw_rad: Tensor
    velocity_mps: Tensor
    score: Tensor
    label: Tensor


@dataclass(frozen=True, eq=False)
class MapElements:
    """Polylines of one sample, best first.

    Attributes:
        points_m: (P, Kp, 2) vertices (x forward, y left).
        score: (P,).
        label: (P,) index into `priormap.data.MAP_CLASSES`.
    """

    points_m: Tensor
    score: Tensor
    label: Tensor


@torch.no_grad()
def decode_detections(
    output: DetectionOutput, num_output: int, score_threshold: float = 0.0
) -> list[Detections]:
    """Top-`num_output` (anchor, class) pairs of each sample, rescored by sigmoid(centerness)."""
    final = output.final
    scores = final.cls_logits.float().sigmoid()  # (B, A, K)
    B, A, K = scores.shape  # notation letters
    out = []
    for b in range(B):
        top_scores, flat = scores[b].flatten().topk(min(num_output, A * K))
        anchor, label = flat // K, flat % K
        top_scores = top_scores * final.quality[b, anchor, 0].float().sigmoid()
        order = top_scores.argsort(descending=True)
        anchor, label, top_scores = anchor[order], label[order], top_scores[order]
        keep = top_scores >= score_threshold
        anchor, label, top_scores = anchor[keep], label[keep], top_scores[keep]
        box = final.boxes[b, anchor].float()
        size_wlh = box[:, W : H + 1].exp()
        out.append(
            Detections(
                center_m=box[:, X : Z + 1],
                size_lwh_m=size_wlh[:, [1, 0, 2]],
                yaw_rad=torch.atan2(box[:, SIN_YAW], box[:, COS_YAW]),
                velocity_mps=box[:, VX : VZ + 1],
                score=top_scores,
                label=label,
            )
        )
    return out


@torch.no_grad()
def decode_map(output: MapOutput, num_output: int, score_threshold: float = 0.0) -> list[MapElements]:
    """Top-`num_output` (polyline, class) pairs of each sample."""
    final = output.final
    scores = final.cls_logits.float().sigmoid()  # (B, Q, C)
    B, Q, C = scores.shape  # notation letters
    out = []
    for b in range(B):
        top_scores, flat = scores[b].flatten().topk(min(num_output, Q * C))
        keep = top_scores >= score_threshold
        top_scores, flat = top_scores[keep], flat[keep]
        out.append(MapElements(final.points_m[b, flat // C].float(), top_scores, flat % C))
    return out
