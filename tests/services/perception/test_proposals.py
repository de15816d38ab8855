"""BEV box proposals: targets drawn where the selection reads them, local maxima, range, and the wiring."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from priormap.errors import InvalidArgument
from priormap_perception.model.anchors import COS_YAW, SIN_YAW, W, X, Y
from priormap_perception.model.config_io import with_overrides
from priormap_perception.model.losses import Targets, total_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.presets import preset
from priormap_perception.model.proposals import BoxProposals, heatmap_targets

from .fixtures import make_batch

GRID = preset("small").grid  # 64 x 64 cells of 1.6 m over +-51.2 m
NUM_CLASSES = 4


def encoded(x: float, y: float, length: float = 4.5, width: float = 1.9, yaw: float = 0.0) -> Tensor:
    """One encoded box (x, y, z, log w, log l, log h, sin, cos, vx, vy)."""
    box = torch.zeros(10)
    box[X], box[Y], box[2] = x, y, 0.8
    box[W], box[W + 1], box[W + 2] = math.log(width), math.log(length), math.log(1.6)
    box[SIN_YAW], box[COS_YAW] = math.sin(yaw), math.cos(yaw)
    return box


class FixedHeatmap(nn.Module):
    """Stands in for the heatmap convs: returns given logits whatever the BEV."""

    def __init__(self, logits: Tensor) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, bev: Tensor) -> Tensor:
        return self.logits.expand(bev.shape[0], -1, -1, -1)


def cell_centre(index: int) -> float:
    """Centre of a row or column of `GRID`, metres (one decimal)."""
    return round(-51.2 + (index + 0.5) * 1.6, 1)


def proposals_reading(targets: Tensor, num: int, range_m: float = 50.0) -> BoxProposals:
    head = BoxProposals(8, NUM_CLASSES, GRID, num, range_m)
    head.heatmap = FixedHeatmap(torch.logit(targets.clamp(1e-4, 1 - 1e-4)))  # type: ignore[assignment]
    return head


def test_a_box_centre_peaks_in_its_cell_and_the_proposal_sits_on_that_cell_with_its_class() -> None:
    boxes = torch.stack([encoded(10.3, -4.1), encoded(-20.7, 33.3, yaw=1.2)])
    heat = heatmap_targets([boxes], [torch.tensor([2, 1])], GRID, NUM_CLASSES, min_sigma=1.0)
    assert heat.shape == (1, NUM_CLASSES, 64, 64) and int(heat.eq(1.0).sum()) == 2
    assert not heat[0, 0].any() and not heat[0, 3].any()
    _, anchors, features = proposals_reading(heat, 2)(torch.zeros(1, 8, 64, 64))
    assert anchors.shape == (1, 2, 11) and features.shape == (1, 2, 8)
    placed = anchors[0, :, X : Y + 1]
    for box in boxes:  # each box has a proposal within half a cell on each axis
        offset = (placed - box[X : Y + 1]).abs()
        assert bool(((offset[:, 0] <= 0.8) & (offset[:, 1] <= 0.8)).any())


def test_the_gaussian_widens_with_the_footprint_and_overlaps_keep_the_maximum() -> None:
    long_box = encoded(0.5, 0.5, length=16.0, width=2.0)  # 10 cells long along x
    heat = heatmap_targets([long_box[None]], [torch.tensor([0])], GRID, NUM_CLASSES, min_sigma=1.0)[0, 0]
    row, col = 32, 32  # the cell holding (0.5, 0.5)
    assert float(heat[row, col]) == 1.0
    assert float(heat[row, col + 3]) > 10 * float(heat[row + 3, col])  # wider along the box
    pair = torch.stack([encoded(0.5, 0.5), encoded(2.1, 0.5)])  # adjacent cells, one class
    both = heatmap_targets([pair], [torch.tensor([0, 0])], GRID, NUM_CLASSES, min_sigma=1.0)[0, 0]
    assert float(both[row, col]) == 1.0 and float(both[row, col + 1]) == 1.0
    singles = [heatmap_targets([b[None]], [torch.tensor([0])], GRID, NUM_CLASSES, 1.0)[0, 0] for b in pair]
    torch.testing.assert_close(both, torch.maximum(*singles))
    off_grid = heatmap_targets([encoded(60.0, 0.0)[None]], [torch.tensor([0])], GRID, NUM_CLASSES, 1.0)
    assert not off_grid.any()


def test_proposals_are_local_maxima_within_the_detection_range() -> None:
    heat = torch.zeros(1, NUM_CLASSES, 64, 64)
    heat[0, 1, 32, 32], heat[0, 1, 32, 33] = 0.9, 0.8  # a peak and its weaker neighbour
    heat[0, 1, 40, 40] = 0.7  # a second peak
    heat[0, 2, 0, 0] = 0.95  # a corner cell, about 71 m away: out of range
    _, anchors, _ = proposals_reading(heat, 2)(torch.zeros(1, 8, 64, 64))
    cells = {(round(float(a[Y]), 1), round(float(a[X]), 1)) for a in anchors[0].detach()}
    assert cells == {(cell_centre(32), cell_centre(32)), (cell_centre(40), cell_centre(40))}


def test_the_head_places_proposals_trains_their_heatmap_and_keeps_its_query_count() -> None:
    torch.manual_seed(0)
    plain = PerceptionModel(preset("tiny"))
    assert plain.detection.proposals is None and plain.detection.anchors.shape[0] == 96
    config = with_overrides(preset("tiny"), ["detection.num_proposals=40"])
    model = PerceptionModel(config).train()
    assert model.detection.anchors.shape[0] == 56  # the other 40 slots are placed per frame
    batch = make_batch(config)
    output = model(ModelInputs.from_batch(batch))
    assert output.detection.proposal_logits is not None
    assert output.detection.proposal_logits.shape == (2, config.detection.num_classes, 32, 32)
    assert output.detection.final.boxes.shape == (2, 96, 11)
    loss = total_loss(output, Targets.from_batch(batch, config), config)
    assert float(loss.parts["det_proposal"]) > 0
    assert model.detection.proposals is not None
    conv = model.detection.proposals.heatmap[0]
    assert isinstance(conv, nn.Conv2d)
    grad = torch.autograd.grad(loss.total, [conv.weight, model.detection.proposals.templates])
    assert all(g.abs().sum() > 0 for g in grad)
    with pytest.raises(InvalidArgument, match="num_proposals"):
        with_overrides(preset("tiny"), ["detection.num_proposals=97"])
    for bad in ("proposal_weight=-1", "proposal_min_sigma_cells=0"):
        with pytest.raises(InvalidArgument, match=bad.split("=")[0]):
            with_overrides(preset("tiny"), [f"detection.{bad}"])
