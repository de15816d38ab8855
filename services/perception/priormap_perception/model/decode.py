"""Top-k decoding of the heads' last layer into boxes and polylines (SparseDrive decoders).

SparseDrive's box decoder keeps the top-k (anchor, class) pairs by class probability and rescores each by
its centerness, without NMS: one-to-one matching teaches a trained head one box per object. Two
inference-time options, both off by default, serve a head that has not got there: a power on the
centerness (how far the score trusts the predicted localisation over the class) and a greedy per-class
suppression by BEV centre distance (CenterPoint's circle NMS), since the AV2 evaluator counts every
further box near an object as a false positive. The suppression's clusters can also vote: the boxes a
kept box suppressed raise its score (several queries agreeing on an object), or pull its centre.

Outputs live in the model's ego frame (the physical ego frame at inference, where no augmentation is applied).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from priormap.errors import InvalidArgument
from priormap_perception.model.anchors import COS_YAW, SIN_YAW, VX, VZ, H, L, W, X, Z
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
        score: (M,) class probability x centerness (to the decoder's power).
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


def cluster_near(center_xy: Tensor, label: Tensor, radius_m: float | Tensor) -> Tensor:
    """Greedy circle NMS as clusters: for each box, the kept box it belongs to (itself when kept).

    Boxes are taken best first; a box within `radius_m` of a kept box of its class joins the first
    such box instead of being kept, so a box only ever joins a better one.

    Args:
        center_xy: (M, 2) centres, sorted best first.
        label: (M,) classes.
        radius_m: suppression radius, one for all or (M,) one per box (the radius of a box is the one it
            suppresses within).

    Returns:
        (M,) long: the index of each box's kept box.
    """
    m = center_xy.shape[0]
    xy = center_xy.double()
    radius = torch.as_tensor(radius_m, dtype=torch.float64, device=xy.device).reshape(-1, 1)
    close = (torch.cdist(xy, xy) < radius) & (label[:, None] == label[None, :])
    close = close.triu(diagonal=1).cpu()  # row i: the worse boxes that box i suppresses
    free = torch.ones(m, dtype=torch.bool)
    owner = torch.arange(m)
    for i in range(m):
        if free[i]:
            joined = free & close[i]
            owner[joined] = i
            free &= ~joined
    return owner.to(center_xy.device)


def suppress_near(center_xy: Tensor, label: Tensor, radius_m: float | Tensor) -> Tensor:
    """Greedy circle NMS: the (M,) bool mask of the boxes kept (arguments as `cluster_near`)."""
    owner = cluster_near(center_xy, label, radius_m)
    return owner == torch.arange(owner.shape[0], device=owner.device)


def fuse_clusters(
    box: Tensor, score: Tensor, owner: Tensor, fuse_centers: float, vote: float
) -> tuple[Tensor, Tensor]:
    """Each kept box's centre and score from its cluster (the kept box and the boxes that joined it).

    The centre moves `fuse_centers` of the way to the cluster's score-weighted mean centre; the score
    becomes 1 - (1 - s_kept) * prod(1 - vote * s_joined), so several boxes agreeing on an object raise it
    (0: unchanged; 1: a noisy-or). Rows of boxes that joined another are returned unchanged.
    """
    box, score = box.clone(), score.clone()
    m = score.shape[0]
    weight = score.double()
    if fuse_centers > 0:
        centre = box[:, X : Z + 1].double()
        total = torch.zeros(m, dtype=torch.float64, device=box.device).index_add_(0, owner, weight)
        summed = torch.zeros(m, 3, dtype=torch.float64, device=box.device)
        summed.index_add_(0, owner, centre * weight[:, None])
        mean = summed / total.clamp(min=1e-12)[:, None]
        kept = owner == torch.arange(m, device=box.device)
        moved = centre + fuse_centers * (mean - centre)
        box[kept, X : Z + 1] = moved[kept].to(box.dtype)
    if vote > 0:
        joined = owner != torch.arange(m, device=box.device)
        log_miss = torch.zeros(m, dtype=torch.float64, device=box.device)
        log_miss.index_add_(0, owner[joined], torch.log1p(-vote * weight[joined].clamp(max=1 - 1e-12)))
        miss = (1 - weight) * log_miss.exp()
        score = torch.where(joined, score, (1 - miss).to(score.dtype))
    return box, score


@dataclass(frozen=True)
class BoxDecoding:
    """How boxes are ranked and thinned at inference (training is unaffected); the defaults are SparseDrive's.

    Attributes:
        quality_power: score = class probability x sigmoid(centerness) ** power (0: the class alone).
        nms_radius_m: > 0 drops, best first, a box within this BEV distance of a better box of its class.
        nms_size_scale: > 0 widens each box's radius to this times half its larger BEV extent (length or
            width), so that it scales with the object: about 2 m for a car at 1, 0.4 m for a person.
        max_boxes: (anchor, class) pairs kept by the top-k before suppression (0: the model's
            `num_output`). A pair only enters its own class's ranking, so more pairs let a less likely
            class of an anchor (a box truck the model calls a car first) be scored without moving
            any other class's boxes.
        fuse_centers: with suppression, how far (0 to 1) a kept box's centre moves to the score-weighted
            mean centre of the boxes it suppressed and its own.
        vote: with suppression, how much (0 to 1) the boxes a kept box suppressed raise its score
            (`fuse_clusters`).
    """

    quality_power: float = 1.0
    nms_radius_m: float = 0.0
    nms_size_scale: float = 0.0
    max_boxes: int = 0
    fuse_centers: float = 0.0
    vote: float = 0.0

    def __post_init__(self) -> None:
        for name in ("quality_power", "nms_radius_m", "nms_size_scale"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value < math.inf):  # also refuses NaN
                raise InvalidArgument(name, f"must be a finite number >= 0, got {value!r}")
        if isinstance(self.max_boxes, bool) or not isinstance(self.max_boxes, int) or self.max_boxes < 0:
            raise InvalidArgument("max_boxes", f"must be a whole number >= 0, got {self.max_boxes!r}")
        for name in ("fuse_centers", "vote"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value <= 1):
                raise InvalidArgument(name, f"must be a number in [0, 1], got {value!r}")

    @property
    def suppresses(self) -> bool:
        """Whether any box can be dropped for a better one."""
        return self.nms_radius_m > 0 or self.nms_size_scale > 0

    def to_json(self) -> dict[str, float]:
        """The settings as recorded with predictions."""
        return dataclasses.asdict(self)


SPARSEDRIVE = BoxDecoding()


@torch.no_grad()
def decode_detections(
    output: DetectionOutput,
    num_output: int,
    score_threshold: float = 0.0,
    decoding: BoxDecoding = SPARSEDRIVE,
) -> list[Detections]:
    """Top-`num_output` (anchor, class) pairs of each sample, rescored by sigmoid(centerness).

    Args:
        output: the detection head's output.
        num_output: pairs kept by the class-probability top-k (before any suppression), unless
            `decoding.max_boxes` says otherwise.
        score_threshold: boxes scoring below it are dropped.
        decoding: the score's power on the centerness and the optional suppression.
    """
    final = output.final
    scores = final.cls_logits.float().sigmoid()  # (B, A, K)
    B, A, K = scores.shape  # notation letters
    out = []
    for b in range(B):
        top_scores, flat = scores[b].flatten().topk(min(decoding.max_boxes or num_output, A * K))
        anchor, label = flat // K, flat % K
        quality = final.quality[b, anchor, 0].float().sigmoid()
        power = decoding.quality_power
        top_scores = top_scores * (quality if power == 1.0 else quality**power)
        order = top_scores.argsort(descending=True)
        anchor, label, top_scores = anchor[order], label[order], top_scores[order]
        keep = top_scores >= score_threshold
        anchor, label, top_scores = anchor[keep], label[keep], top_scores[keep]
        box = final.boxes[b, anchor].float()
        if decoding.suppresses:
            half_extent = box[:, W : L + 1].exp().amax(-1) / 2
            radius = (decoding.nms_size_scale * half_extent).clamp(min=decoding.nms_radius_m)
            owner = cluster_near(box[:, X : X + 2], label, radius)
            if decoding.fuse_centers > 0 or decoding.vote > 0:
                box, top_scores = fuse_clusters(box, top_scores, owner, decoding.fuse_centers, decoding.vote)
            kept = (owner == torch.arange(owner.shape[0], device=owner.device)).nonzero()[:, 0]
            kept = kept[top_scores[kept].argsort(descending=True, stable=True)]
            anchor, label, top_scores, box = anchor[kept], label[kept], top_scores[kept], box[kept]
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
