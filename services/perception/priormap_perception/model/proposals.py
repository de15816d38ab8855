"""BEV box proposals: a dense heatmap of box centres whose peaks place part of the box queries.

The sparse box head starts every query from a learnt anchor at a fixed place; a query has to learn to
move several metres to reach an object, and until it has, the input only switches its score (gate 1 in
`docs/results.md` measured this for the map head). Query initialisation from a dense heatmap
(TransFusion's, CenterPoint's targets) gives the head input-dependent starting points from the first
step: a 3x3 conv, ReLU and 1x1 conv predict per class and BEV cell whether a box centre lies there; the
`num_proposals` highest local maxima (over classes and cells, within the detection range) become
anchors at the cell centre with their class's learnt template (z, size, yaw), and their features start
from the fused BEV at the cell plus a class embedding. Trained with the Gaussian focal loss on
CenterNet-style targets (`heatmap_targets`). Off in every preset: on the `small` world it raised car and
sign AP but lost bollards and map mAP, no net gain (`docs/results.md`, gate 3).

Notation:
    B: batch size; E: BEV channels (= embed dims); K: classes; S: BEV cells per side; P: proposals;
    M: boxes of one sample.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.anchors import BOX_DIMS, COS_YAW, SIN_YAW, W, X, Y
from priormap_perception.model.bev_segmentation import cell_centres
from priormap_perception.model.config import BevGridConfig
from priormap_perception.model.perspective import heatmap_convs


class BoxProposals(nn.Module):
    """Centre heatmap on the fused BEV and the anchors and features of its top peaks."""

    def __init__(
        self, channels: int, num_classes: int, grid: BevGridConfig, num_proposals: int, range_m: float
    ) -> None:
        super().__init__()
        self.num_proposals = num_proposals
        self.heatmap = heatmap_convs(channels, num_classes)
        template = torch.zeros(num_classes, BOX_DIMS)
        template[:, W : W + 3] = 1.0  # the default anchor's log sizes and heading (`anchors`)
        template[:, SIN_YAW] = 1.0
        self.templates = nn.Parameter(template)  # (K, 11); x and y are replaced by the cell centre
        self.feature = nn.Linear(channels, channels)
        self.class_embedding = nn.Embedding(num_classes, channels)
        centres = cell_centres(grid).view(-1, 2)  # (S S, 2)
        self.register_buffer("centres", centres, persistent=False)
        self.register_buffer("in_range", centres.norm(dim=-1) < range_m, persistent=False)

    centres: Tensor
    in_range: Tensor

    def forward(self, bev: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, E, S, S) -> heatmap logits (B, K, S, S), anchors (B, P, 11) and features (B, P, E)."""
        logits: Tensor = self.heatmap(bev)
        prob = logits.detach().sigmoid()
        peaks = prob * (prob == F.max_pool2d(prob, 3, stride=1, padding=1))  # local maxima per class
        peaks = peaks.flatten(2).masked_fill(~self.in_range, -1.0)  # (B, K, S S)
        top = peaks.flatten(1).topk(self.num_proposals, dim=1).indices  # (B, P) over (class, cell)
        cls, cell = top // peaks.shape[2], top % peaks.shape[2]
        anchors = torch.cat([self.centres[cell], self.templates[cls][..., Y + 1 :]], dim=-1)
        cells = bev.flatten(2).transpose(1, 2)  # (B, S S, E)
        at_cell = cells.gather(1, cell[..., None].expand(-1, -1, cells.shape[-1]))
        features = self.feature(at_cell) + self.class_embedding(cls)
        return logits, anchors, features


def heatmap_targets(
    boxes: Sequence[Tensor], labels: Sequence[Tensor], grid: BevGridConfig, num_classes: int, min_sigma: float
) -> Tensor:
    """Per-class BEV heatmaps of the box centres.

    A box whose centre lies on the grid puts exactly 1 in the cell holding it; around it an axis-aligned
    Gaussian decays with sigmas of one sixth of the box footprint's extent, at least `min_sigma` cells.
    Overlapping boxes of one class take the maximum.

    Args:
        boxes: B tensors (M_i, >= 8) encoded boxes (x, y, z, log w, log l, log h, sin, cos, ...).
        labels: B tensors (M_i,) class indices.
        grid: the BEV grid.
        num_classes: K.
        min_sigma: the smallest sigma, in cells.

    Returns:
        (B, K, S, S) targets in [0, 1].
    """
    maps = [
        _sample_heatmap(box.detach().float().cpu(), label.cpu().long(), grid, num_classes, min_sigma)
        for box, label in zip(boxes, labels, strict=True)
    ]
    out = torch.stack(maps) if maps else torch.zeros(0, num_classes, grid.size, grid.size)
    return out.to(boxes[0].device) if boxes else out


def _sample_heatmap(
    box: Tensor, label: Tensor, grid: BevGridConfig, num_classes: int, min_sigma: float
) -> Tensor:
    """(M, >= 8) boxes and (M,) labels of one sample -> (K, S, S) heatmaps (`heatmap_targets`)."""
    S = grid.size
    cell = torch.tensor(grid.cell_m)
    col_row = (box[:, X : Y + 1] - torch.tensor([grid.x_range_m[0], grid.y_range_m[0]])) / cell
    on_grid = ((col_row >= 0) & (col_row < S)).all(-1)
    out = torch.zeros(num_classes, S * S)
    if not on_grid.any():
        return out.view(num_classes, S, S)
    box, label, col_row = box[on_grid], label[on_grid], col_row[on_grid].floor().long()
    w, length = box[:, W].exp(), box[:, W + 1].exp()
    s, c = box[:, SIN_YAW].abs(), box[:, COS_YAW].abs()
    extent = torch.stack([length * c + w * s, length * s + w * c], dim=-1)  # (M, 2) footprint, metres
    sigma = (extent / cell / 6.0).clamp(min=min_sigma) * cell  # (M, 2) metres
    d = (cell_centres(grid).view(1, -1, 2) - box[:, None, X : Y + 1]) / sigma[:, None]  # (M, S S, 2)
    gauss = torch.exp(-0.5 * d.square().sum(-1))
    gauss = gauss.scatter(1, (col_row[:, 1] * S + col_row[:, 0])[:, None], 1.0)
    out = out.scatter_reduce(0, label[:, None].expand(-1, S * S), gauss, reduce="amax")
    return out.view(num_classes, S, S)
