"""Auxiliary BEV map segmentation: a dense training signal for the fused BEV (MapTRv2-style).

The map head's sparse queries give the BEV encoders a weak signal: a few matched polylines per sample,
read through a handful of sampled points. This head adds a dense one during training: for every class
(`MAP_CLASSES` order), the BEV cells whose centre lies within `half_width_m` of a ground-truth element,
predicted by a 1x1 conv from the fused BEV, trained with the focal loss (`losses.bev_segmentation_loss`).
Only the mapping region is supervised (there is no ground truth outside it). At inference nothing reads
it.

Notation:
    B: batch size; C: map classes; S: BEV cells per side (rows index y, columns index x); P: elements of
    one sample; K: points per element.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig

PRIOR_PROB = 0.01


class BevSegmentationHead(nn.Module):
    """1x1 conv from the fused BEV to per-class logits."""

    def __init__(self, channels: int, num_classes: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, num_classes, 1)
        assert self.conv.bias is not None
        nn.init.constant_(self.conv.bias, -math.log((1 - PRIOR_PROB) / PRIOR_PROB))

    def forward(self, bev: Tensor) -> Tensor:
        """(B, E, S, S) -> (B, C, S, S) logits."""
        out: Tensor = self.conv(bev)
        return out


def cell_centres(grid: BevGridConfig, device: torch.device | str = "cpu") -> Tensor:
    """(S, S, 2) ego (x, y) of every cell centre, [row, col]."""
    sx, sy = grid.cell_m
    x = grid.x_range_m[0] + (torch.arange(grid.size, device=device, dtype=torch.float32) + 0.5) * sx
    y = grid.y_range_m[0] + (torch.arange(grid.size, device=device, dtype=torch.float32) + 0.5) * sy
    gy, gx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def distance_to_polylines(points: Tensor, polylines: Tensor) -> Tensor:
    """(Q, 2) points, (P, K, 2) polylines -> (Q,) distance to the nearest segment (inf with no element)."""
    if polylines.shape[0] == 0:
        return points.new_full((points.shape[0],), math.inf)
    a, b = polylines[:, :-1].reshape(-1, 2), polylines[:, 1:].reshape(-1, 2)  # (M, 2) segment ends
    ab = b - a
    t = ((points[:, None] - a[None]) * ab[None]).sum(-1) / ab.square().sum(-1).clamp(min=1e-9)[None]
    nearest = a[None] + t.clamp(0.0, 1.0)[..., None] * ab[None]  # (Q, M, 2)
    distance: Tensor = (points[:, None] - nearest).norm(dim=-1).amin(dim=1)
    return distance


def segmentation_targets(
    polylines: Sequence[Tensor],
    labels: Sequence[Tensor],
    grid: BevGridConfig,
    roi_m: tuple[float, float],
    num_classes: int,
    half_width_cells: float,
) -> tuple[Tensor, Tensor]:
    """Per-class masks of the cells near each sample's elements, and the supervised region.

    Args:
        polylines: B tensors (P_i, K, 2) in metres (the model's frame).
        labels: B tensors (P_i,) class indices.
        grid: the BEV grid.
        roi_m: (x, y) half extents of the mapping region.
        num_classes: C.
        half_width_cells: a cell counts for an element whose nearest segment is within this many cell
            edges of its centre.

    Returns:
        targets (B, C, S, S) float in {0, 1} and the region (S, S) bool.
    """
    centres = cell_centres(grid, polylines[0].device if polylines else "cpu")  # (S, S, 2)
    half_width_m = half_width_cells * max(grid.cell_m)
    flat = centres.view(-1, 2)
    region = (centres[..., 0].abs() <= roi_m[0]) & (centres[..., 1].abs() <= roi_m[1])
    targets = flat.new_zeros(len(polylines), num_classes, grid.size * grid.size)
    for b, (lines, classes) in enumerate(zip(polylines, labels, strict=True)):
        for c in range(num_classes):
            near = distance_to_polylines(flat, lines[classes == c].float()) <= half_width_m
            targets[b, c] = near.float()
    return targets.view(len(polylines), num_classes, grid.size, grid.size), region
