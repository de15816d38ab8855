"""Query denoising for the box head (Sparse4Dv3; DualViewMapDet uses 5 groups on AV2).

In training, each ground-truth box is copied into every denoising group twice: once with a small noise (a
positive, trained to regress back to its box and to score its class) and once pushed well away (a
negative, trained to score background). The copies enter the decoder as extra queries beside the normal
anchors. They give the refinement layers dense, near-target supervision from the first step, which is what
a Hungarian-matched detector lacks early in training; the normal queries cannot see them, so inference is
unchanged.

Notation:
    B: batch size; G: denoising groups; M: box slots per group; Q = G x 2M denoising queries;
    A: normal anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from priormap_perception.model.anchors import BOX_DIMS, COS_YAW, SIN_YAW, X, Y
from priormap_perception.model.config import DetectionHeadConfig

IGNORE = -2  # label of a query without any loss (padding, or a negative that landed on another box)
BACKGROUND = -1  # label of a negative query


@dataclass(frozen=True, eq=False)
class DenoisingQueries:
    """Noised copies of the ground truth, with what each copy must predict.

    Attributes:
        anchors: (B, Q, 11) noised boxes in the anchor layout (vz = 0).
        labels: (B, Q) class index for positives, `BACKGROUND` for negatives, `IGNORE` for no loss.
        box_targets: (B, Q, 10) the encoded box a positive regresses to (zeros elsewhere).
        padding: (B, Q) True for slots past a sample's boxes (masked as attention keys).
        num_groups: G.
    """

    anchors: Tensor
    labels: Tensor
    box_targets: Tensor
    padding: Tensor
    num_groups: int

    @property
    def num_queries(self) -> int:
        """Q."""
        return int(self.anchors.shape[1])

    @property
    def positive(self) -> Tensor:
        """(B, Q) queries that regress to a box."""
        return self.labels >= 0

    def attention_mask(self, num_normal: int) -> Tensor:
        """(A + Q, A + Q) bool, True where a query may not attend to a key.

        Normal queries see only normal queries; a denoising query sees the normal queries and its own group.
        """
        q = self.num_queries
        size = q // self.num_groups
        total = num_normal + q
        group = torch.full((total,), -1, dtype=torch.long, device=self.anchors.device)
        group[num_normal:] = torch.arange(q, device=self.anchors.device) // size
        query_group, key_group = group[:, None], group[None, :]
        blocked: Tensor = (key_group >= 0) & (key_group != query_group)
        return blocked

    def key_padding(self, num_normal: int) -> Tensor:
        """(B, A + Q) bool, True for padded denoising slots (never attended to)."""
        pad = self.padding.new_zeros(self.padding.shape[0], num_normal)
        return torch.cat([pad, self.padding], dim=1)


def make_denoising(
    boxes: tuple[Tensor, ...],
    labels: tuple[Tensor, ...],
    config: DetectionHeadConfig,
    generator: torch.Generator | None = None,
) -> DenoisingQueries | None:
    """Denoising queries for a batch, or None when denoising is off or the batch holds no box.

    Positives get uniform noise in [-1, 1] x `dn_noise_scale` on every encoded dimension; negatives get
    [1, 2] x the scale with a random sign, so their centres are at least one scale away from their box
    along each axis. A negative whose centre lands within one scale of another box of its sample in x and
    y (whatever its height) would teach "background" on top of an object, so it is ignored instead.
    Samples with more than `max_dn_gt` boxes use a random subset per group.

    Args:
        boxes: B tensors (M_i, 10) encoded ground truth (`losses.Targets.boxes`).
        labels: B tensors (M_i,) class indices.
        config: the box head's settings.
        generator: randomness (the trainer's seeded generator).
    """
    if config.num_dn_groups <= 0 or not boxes:
        return None
    counts = [int(b.shape[0]) for b in boxes]
    m = min(config.max_dn_gt, max(counts))
    if m == 0:
        return None
    device = boxes[0].device
    scale = torch.tensor(config.dn_noise_scale, dtype=torch.float32, device=device)  # (10,)
    g, batch = config.num_dn_groups, len(boxes)
    gt = torch.zeros(batch, g, m, 10, device=device)
    gt_labels = torch.full((batch, g, m), IGNORE, dtype=torch.long, device=device)
    for i, (b, lab) in enumerate(zip(boxes, labels, strict=True)):
        n = min(counts[i], m)
        for group in range(g):
            pick = torch.randperm(counts[i], generator=generator, device="cpu")[:n].to(device)
            gt[i, group, :n] = b[pick].float()
            gt_labels[i, group, :n] = lab[pick]
    padded = gt_labels == IGNORE  # (B, G, M)

    def uniform(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator, device="cpu").to(device)

    positive = gt + (uniform(batch, g, m, 10) * 2 - 1) * scale
    sign = torch.where(uniform(batch, g, m, 10) > 0.5, 1.0, -1.0)
    negative = gt + sign * (uniform(batch, g, m, 10) + 1) * scale
    neg_labels = torch.full_like(gt_labels, BACKGROUND)
    for i, b in enumerate(boxes):
        if counts[i] == 0:
            continue
        gap = negative[i, :, :, None, X : Y + 1] - b[None, None, :, X : Y + 1].float()  # (G, M, Mi, 2)
        gap = gap.abs()
        near = (gap <= scale[X : Y + 1]).all(dim=-1).any(dim=-1)  # (G, M)
        neg_labels[i][near] = IGNORE
    neg_labels[padded] = IGNORE

    noised = torch.cat([positive, negative], dim=2)  # (B, G, 2M, 10)
    yaw = noised[..., SIN_YAW : COS_YAW + 1]
    noised = torch.cat(
        [
            noised[..., :SIN_YAW],
            yaw / yaw.norm(dim=-1, keepdim=True).clamp(min=1e-6),
            noised[..., COS_YAW + 1 :],
            noised.new_zeros(*noised.shape[:-1], BOX_DIMS - 10),  # vz
        ],
        dim=-1,
    )  # (B, G, 2M, 11)
    q = g * 2 * m
    return DenoisingQueries(
        anchors=noised.reshape(batch, q, BOX_DIMS),
        labels=torch.cat([gt_labels, neg_labels], dim=2).reshape(batch, q),
        box_targets=torch.cat([gt, torch.zeros_like(gt)], dim=2).reshape(batch, q, 10),
        padding=torch.cat([padded, padded], dim=2).reshape(batch, q),
        num_groups=g,
    )
