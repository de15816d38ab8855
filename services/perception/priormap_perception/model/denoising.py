"""Query denoising for the box head (Sparse4Dv3; DualViewMapDet uses 5 groups on AV2).

In training, each ground-truth box is copied into every denoising group twice: once with a small noise (a
positive, trained to regress back to its box and to score its class) and once pushed well away (a
negative, trained to score background). The copies enter the decoder as extra queries beside the normal
anchors. They give the refinement layers dense, near-target supervision from the first step, which is what
a Hungarian-matched detector lacks early in training; the normal queries cannot see them, so inference is
unchanged.

Temporal denoising (Sparse4Dv3; DualViewMapDet carries 3 of its 5 groups): in sequential training, a few
groups leave a frame with their final features and boxes and enter the next frame after its first decoder
layer, where they replace as many fresh groups. There they are re-targeted by track: a positive regresses to
its object's box in the new frame, or scores background once the object is gone. That supervises what the
instance bank does at inference, carrying an instance's features from frame to frame, with dense targets.

Notation:
    B: batch size; G: denoising groups; M: box slots per group; Q = G x 2M denoising queries;
    A: normal anchors; Gt: carried groups; S = 2M slots per group; Mf: boxes of a frame; E: embed dims.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from priormap_perception.model.anchors import BOX_DIMS, COS_YAW, SIN_YAW, X, Y
from priormap_perception.model.config import DetectionHeadConfig

IGNORE = -2  # label of a query without any loss (padding, or a negative that landed on another box)
BACKGROUND = -1  # label of a negative query
UNTRACKED = -1  # track key of a query that follows no box (negatives, padding, boxes without a track)


@dataclass(frozen=True, eq=False)
class DenoisingQueries:
    """Noised copies of the ground truth, with what each copy must predict.

    Attributes:
        anchors: (B, Q, 11) noised boxes in the anchor layout (vz = 0).
        labels: (B, Q) class index for positives, `BACKGROUND` for negatives, `IGNORE` for no loss.
        box_targets: (B, Q, 10) the encoded box a positive regresses to (zeros elsewhere).
        padding: (B, Q) True for slots past a sample's boxes (masked as attention keys).
        num_groups: G.
        track_ids: (B, Q) track key of the box a positive follows, `UNTRACKED` elsewhere.
        frame_boxes: (B, Mf, 10) all encoded boxes of the frame (zeros on padding), to re-target carried
            groups by track.
        frame_labels: (B, Mf) their classes, `IGNORE` on padding.
        frame_track_ids: (B, Mf) their track keys, `UNTRACKED` on padding.
        carry_groups: (Gt,) the groups to carry to the next frame (empty: none).
    """

    anchors: Tensor
    labels: Tensor
    box_targets: Tensor
    padding: Tensor
    num_groups: int
    track_ids: Tensor
    frame_boxes: Tensor
    frame_labels: Tensor
    frame_track_ids: Tensor
    carry_groups: Tensor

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


def near_a_box(boxes: Tensor, frame_boxes: Tensor, frame_labels: Tensor, scale: Tensor) -> Tensor:
    """(B, ...) True where a box's centre is within one noise scale of a frame box in x and y.

    Such a query would teach "background" on top of an object, so it is ignored instead.

    Args:
        boxes: (B, ..., >= 2) query boxes (x, y first).
        frame_boxes: (B, Mf, >= 2) the frame's boxes.
        frame_labels: (B, Mf) their classes, `IGNORE` on padding.
        scale: (>= 2,) the noise scales (x, y first).
    """
    b = boxes.shape[0]
    centres = boxes[..., X : Y + 1].reshape(b, -1, 1, 2)  # (B, N, 1, 2)
    gap = (centres - frame_boxes[:, None, :, X : Y + 1].to(centres.dtype)).abs()  # (B, N, Mf, 2)
    close = (gap <= scale[X : Y + 1].to(centres.dtype)).all(dim=-1) & (frame_labels != IGNORE)[:, None]
    return close.any(dim=-1).reshape(boxes.shape[:-1])


def make_denoising(
    boxes: tuple[Tensor, ...],
    labels: tuple[Tensor, ...],
    config: DetectionHeadConfig,
    generator: torch.Generator | None = None,
    track_ids: tuple[Tensor, ...] | None = None,
) -> DenoisingQueries | None:
    """Denoising queries for a batch, or None when denoising is off or the batch holds no box.

    Positives get uniform noise in [-1, 1] x `dn_noise_scale` on every encoded dimension; negatives get
    [1, 2] x the scale with a random sign, so their centres are at least one scale away from their box
    along each axis. A negative whose centre lands within one scale of another box of its sample in x and
    y (whatever its height) would teach "background" on top of an object, so it is ignored instead.
    Samples with more than `max_dn_gt` boxes use a random subset per group. With `track_ids` and
    `num_temp_dn_groups` > 0, that many random groups are marked to be carried to the next frame.

    Args:
        boxes: B tensors (M_i, 10) encoded ground truth (`losses.Targets.boxes`).
        labels: B tensors (M_i,) class indices.
        config: the box head's settings.
        generator: randomness (the trainer's seeded generator).
        track_ids: B tensors (M_i,) track keys (`losses.Targets.box_track_ids`); without them no group
            is carried.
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
    ids = track_ids if track_ids is not None else tuple(torch.full_like(lab, UNTRACKED) for lab in labels)
    mf = max(counts)
    frame_boxes = torch.zeros(batch, mf, 10, device=device)
    frame_labels = torch.full((batch, mf), IGNORE, dtype=torch.long, device=device)
    frame_ids = torch.full((batch, mf), UNTRACKED, dtype=torch.long, device=device)
    for i, (b, lab, tid) in enumerate(zip(boxes, labels, ids, strict=True)):
        frame_boxes[i, : counts[i]] = b.float()
        frame_labels[i, : counts[i]] = lab
        frame_ids[i, : counts[i]] = tid
    gt = torch.zeros(batch, g, m, 10, device=device)
    gt_labels = torch.full((batch, g, m), IGNORE, dtype=torch.long, device=device)
    gt_ids = torch.full((batch, g, m), UNTRACKED, dtype=torch.long, device=device)
    for i, (b, lab, tid) in enumerate(zip(boxes, labels, ids, strict=True)):
        n = min(counts[i], m)
        for group in range(g):
            pick = torch.randperm(counts[i], generator=generator, device="cpu")[:n].to(device)
            gt[i, group, :n] = b[pick].float()
            gt_labels[i, group, :n] = lab[pick]
            gt_ids[i, group, :n] = tid[pick]
    padded = gt_labels == IGNORE  # (B, G, M)

    def uniform(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator, device="cpu").to(device)

    positive = gt + (uniform(batch, g, m, 10) * 2 - 1) * scale
    sign = torch.where(uniform(batch, g, m, 10) > 0.5, 1.0, -1.0)
    negative = gt + sign * (uniform(batch, g, m, 10) + 1) * scale
    neg_labels = torch.full_like(gt_labels, BACKGROUND)
    neg_labels[near_a_box(negative, frame_boxes, frame_labels, scale)] = IGNORE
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
    carried = min(config.num_temp_dn_groups, g) if track_ids is not None else 0
    carry = torch.zeros(0, dtype=torch.long)
    if carried:  # drawn only then, so runs without carried groups keep their random stream
        carry = torch.randperm(g, generator=generator, device="cpu")[:carried].sort().values
    return DenoisingQueries(
        anchors=noised.reshape(batch, q, BOX_DIMS),
        labels=torch.cat([gt_labels, neg_labels], dim=2).reshape(batch, q),
        box_targets=torch.cat([gt, torch.zeros_like(gt)], dim=2).reshape(batch, q, 10),
        padding=torch.cat([padded, padded], dim=2).reshape(batch, q),
        num_groups=g,
        track_ids=torch.cat([gt_ids, torch.full_like(gt_ids, UNTRACKED)], dim=2).reshape(batch, q),
        frame_boxes=frame_boxes,
        frame_labels=frame_labels,
        frame_track_ids=frame_ids,
        carry_groups=carry.to(device),
    )


@dataclass(frozen=True, eq=False)
class DenoisingMemory:
    """Denoising groups carried from one training frame to the next (detached).

    Attributes:
        features: (B, Gt, S, E) the groups' final instance features.
        anchors: (B, Gt, S, 11) their final boxes, in the frame's augmented ego frame.
        labels: (B, Gt, S) what each query had to predict: a class, `BACKGROUND` or `IGNORE`.
        track_ids: (B, Gt, S) the track a positive follows, `UNTRACKED` elsewhere.
        padding: (B, Gt, S) slots past a sample's boxes.
    """

    features: Tensor
    anchors: Tensor
    labels: Tensor
    track_ids: Tensor
    padding: Tensor

    @property
    def num_groups(self) -> int:
        """Gt."""
        return int(self.features.shape[1])


def _groups(t: Tensor, g: int) -> Tensor:
    """(B, Q, ...) -> (B, G, Q / G, ...)."""
    return t.reshape(t.shape[0], g, t.shape[1] // g, *t.shape[2:])


def remember_denoising(dn: DenoisingQueries, features: Tensor, boxes: Tensor) -> DenoisingMemory | None:
    """The groups of `dn.carry_groups` after the last layer, or None when none is carried.

    Args:
        dn: the queries that held for the last layer (`carry_denoising`'s result where groups came in).
        features: (B, Q, E) final features of the denoising queries.
        boxes: (B, Q, 11) their final boxes.
    """
    if dn.carry_groups.numel() == 0:
        return None
    g, keep = dn.num_groups, dn.carry_groups

    def pick(t: Tensor) -> Tensor:
        return _groups(t.detach(), g)[:, keep]

    return DenoisingMemory(pick(features), pick(boxes), pick(dn.labels), pick(dn.track_ids), pick(dn.padding))


def carry_denoising(
    dn: DenoisingQueries,
    carried: DenoisingMemory,
    anchors: Tensor,
    valid: Tensor,
    features: Tensor,
    boxes: Tensor,
    noise_scale: tuple[float, ...],
) -> tuple[DenoisingQueries, Tensor, Tensor]:
    """Put the previous frame's carried groups in place of this frame's first Gt groups.

    The carried queries keep their features and their boxes (moved into this frame by the caller), and
    get targets from this frame's boxes by track key: a positive whose track is still labelled takes that
    box and class; one whose track is gone scores background. A query that scores background (such a
    positive, or a carried negative) whose centre now lies within one noise scale of a box in x and y is
    ignored, as fresh negatives are. Groups are padded with inert slots or cut to this frame's group size
    (a group lists its positives first, so cutting drops negatives first).

    Args:
        dn: this frame's fresh queries.
        carried: the previous frame's groups.
        anchors: (B, Gt, S', 11) their boxes in this frame's augmented ego frame.
        valid: (B,) rows whose memory continues (elsewhere the fresh groups stay).
        features: (B, Q, E) the fresh queries' features after the first layer.
        boxes: (B, Q, 11) their boxes after the first layer.
        noise_scale: the 10 noise scales (`DetectionHeadConfig.dn_noise_scale`).

    Returns:
        the queries for the remaining layers, and their features and boxes.
    """
    g = dn.num_groups
    gt = min(carried.num_groups, g)
    size = dn.num_queries // g
    b, _, slots, _ = anchors.shape
    n = min(slots, size)
    ids, pad = carried.track_ids[:, :gt, :n], carried.padding[:, :gt, :n]
    moved = anchors[:, :gt, :n]
    match = (ids[..., None] == dn.frame_track_ids[:, None, None, :]) & (ids[..., None] != UNTRACKED)
    found = match.any(dim=-1)  # (B, Gt, n)
    which = match.to(torch.uint8).argmax(dim=-1)  # (B, Gt, n) first match
    flat = which.reshape(b, -1)
    targets = dn.frame_boxes.gather(1, flat[..., None].expand(-1, -1, 10)).reshape(b, gt, n, 10)
    targets = torch.where(found[..., None], targets, torch.zeros_like(targets))
    labels = torch.where(found, dn.frame_labels.gather(1, flat).reshape(b, gt, n), BACKGROUND)
    scale = torch.tensor(noise_scale, dtype=moved.dtype, device=moved.device)
    near = near_a_box(moved, dn.frame_boxes, dn.frame_labels, scale)  # (B, Gt, n)
    labels = torch.where((labels == BACKGROUND) & near, IGNORE, labels)
    labels = torch.where(pad, IGNORE, labels)
    ids = torch.where(found, ids, UNTRACKED)

    use = valid.to(torch.bool)[:, None, None]  # (B, 1, 1)

    def merge(fresh: Tensor, carried_part: Tensor, fill: float | bool | None) -> Tensor:
        """(B, Q, ...) fresh and (B, Gt, n, ...) carried -> (B, Q, ...)."""
        grouped = _groups(fresh, g)
        incoming = grouped[:, :gt].clone()
        incoming[:, :, :n] = carried_part.to(fresh.dtype)
        if fill is not None:
            incoming[:, :, n:] = fill
        mask = use.reshape(b, 1, 1, *([1] * (fresh.dim() - 2)))
        first = torch.where(mask, incoming, grouped[:, :gt])
        return torch.cat([first, grouped[:, gt:]], dim=1).reshape(fresh.shape)

    queries = DenoisingQueries(
        anchors=merge(dn.anchors, moved, None),
        labels=merge(dn.labels, labels, IGNORE),
        box_targets=merge(dn.box_targets, targets, 0.0),
        padding=merge(dn.padding, pad, True),
        num_groups=g,
        track_ids=merge(dn.track_ids, ids, UNTRACKED),
        frame_boxes=dn.frame_boxes,
        frame_labels=dn.frame_labels,
        frame_track_ids=dn.frame_track_ids,
        carry_groups=dn.carry_groups,
    )
    new_features = merge(features, carried.features[:, :gt, :n], None)
    new_boxes = merge(boxes, moved, None)
    return queries, new_features, new_boxes
