"""Hungarian matching of predictions to ground truth.

The assignment follows SparseDrive's `SparseBox3DTarget` (boxes) and `HungarianLinesAssigner` (polylines).

Notation:
    A: box predictions; M: GT boxes; K: classes; Q: polyline predictions; P: GT polylines;
    R: permutations per GT polyline (2 for an open line, 2 (Kp - 1) for a closed one); Kp: points per line.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
BOX_MATCH_WEIGHTS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
"""Per-dimension L1 weights of the box cost: position and log size only (yaw and velocity ignored)."""


def focal_cost(logits: Tensor, labels: Tensor) -> Tensor:
    """(A, K) logits, (M,) labels -> (A, M) focal classification cost (positive minus negative term)."""
    p = logits.float().sigmoid()
    neg = -(1 - FOCAL_ALPHA) * p.pow(FOCAL_GAMMA) * torch.log(1 - p + 1e-12)
    pos = -FOCAL_ALPHA * (1 - p).pow(FOCAL_GAMMA) * torch.log(p + 1e-12)
    return (pos - neg)[:, labels]


def _assign(cost: Tensor) -> tuple[Tensor, Tensor]:
    if cost.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=cost.device)
        return empty, empty
    rows, cols = linear_sum_assignment(np.nan_to_num(cost.detach().cpu().numpy(), nan=1e8, posinf=1e8))
    return (
        torch.as_tensor(rows, dtype=torch.long, device=cost.device),
        torch.as_tensor(cols, dtype=torch.long, device=cost.device),
    )


def match_boxes(
    logits: Tensor, boxes: Tensor, gt_boxes: Tensor, gt_labels: Tensor, cls_weight: float, box_weight: float
) -> tuple[Tensor, Tensor]:
    """Match one sample's boxes.

    Args:
        logits: (A, K).
        boxes: (A, >=10) predicted encoding.
        gt_boxes: (M, 10) target encoding.
        gt_labels: (M,).
        cls_weight: weight of the classification (focal) cost.
        box_weight: weight of the box (weighted L1) cost.

    Returns:
        prediction indices and GT indices of the matched pairs (min(A, M) each).
    """
    w = torch.tensor(BOX_MATCH_WEIGHTS, device=boxes.device)
    box_cost = ((boxes[:, None, :10].float() - gt_boxes[None].float()).abs() * w).sum(-1)  # (A, M)
    return _assign(cls_weight * focal_cost(logits, gt_labels) + box_weight * box_cost)


def polyline_permutations(points: Tensor, closed_tol: float = 1e-3) -> tuple[Tensor, Tensor]:
    """All equivalent orderings of GT polylines.

    Args:
        points: (P, Kp, 2).
        closed_tol: a line whose first and last points are this close is closed (a ped crossing).

    Returns:
        permutations (P, R, Kp, 2) with R = 2 (Kp - 1) (open lines repeat their 2 orderings) and a (P, R) mask
        of distinct entries.
    """
    P, Kp, _ = points.shape
    r = 2 * (Kp - 1)
    out = points.new_zeros(P, r, Kp, 2)
    mask = torch.zeros(P, r, dtype=torch.bool, device=points.device)
    for i in range(P):
        line = points[i]
        if (line[0] - line[-1]).norm() < closed_tol:
            ring = line[:-1]  # (Kp - 1, 2)
            for s in range(Kp - 1):
                shifted = torch.roll(ring, -s, dims=0)
                out[i, 2 * s] = torch.cat([shifted, shifted[:1]])
                flipped = shifted.flip(0)
                out[i, 2 * s + 1] = torch.cat([flipped, flipped[:1]])
            mask[i] = True
        else:
            out[i, 0::2] = line
            out[i, 1::2] = line.flip(0)
            mask[i, :2] = True
    return out, mask


def match_polylines(
    logits: Tensor,
    points: Tensor,
    gt_perms: Tensor,
    gt_mask: Tensor,
    gt_labels: Tensor,
    cls_weight: float,
    line_weight: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """Match one sample's polylines, permutation-aware; coordinates are roi-normalised.

    Args:
        logits: (Q, C).
        points: (Q, Kp, 2).
        gt_perms: (P, R, Kp, 2).
        gt_mask: (P, R).
        gt_labels: (P,).
        cls_weight: weight of the classification (focal) cost.
        line_weight: weight of the line (L1 per point) cost.

    Returns:
        prediction indices, GT indices, and the best permutation index of each matched GT.
    """
    Kp = points.shape[1]
    diff = (points[:, None, None].float() - gt_perms[None].float()).abs().sum(dim=(-1, -2)) / Kp  # (Q, P, R)
    diff = diff.masked_fill(~gt_mask[None], float("inf"))
    line_cost, best = diff.min(dim=-1)  # (Q, P)
    rows, cols = _assign(cls_weight * focal_cost(logits, gt_labels) + line_weight * line_cost)
    return rows, cols, best[rows, cols]
