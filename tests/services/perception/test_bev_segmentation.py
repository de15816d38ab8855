"""The auxiliary BEV map segmentation: targets drawn where the BEV reads them, and the head's wiring."""

from __future__ import annotations

import pytest
import torch

from priormap_perception.model.bev_segmentation import (
    cell_centres,
    distance_to_polylines,
    segmentation_targets,
)
from priormap_perception.model.config_io import with_overrides
from priormap_perception.model.losses import Targets, bev_segmentation_loss, total_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.presets import preset

from .fixtures import make_batch


def test_a_line_lights_the_cells_it_passes_within_the_region_only() -> None:
    grid = preset("small").grid  # 1.6 m cells
    line = torch.stack([torch.linspace(-40.0, 40.0, 20), torch.full((20,), 3.3)], dim=-1)  # along x
    masks, region = segmentation_targets([line[None]], [torch.tensor([1])], grid, (30.0, 15.0), 3, 0.75)
    assert masks.shape == (1, 3, 64, 64) and not masks[0, 0].any() and not masks[0, 2].any()
    centres = cell_centres(grid)
    lit = masks[0, 1].bool()
    # the rows whose centres are within 1.2 m of y = 3.3: centres 2.4 and 4.0 m
    rows = sorted({int(r) for r in torch.nonzero(lit)[:, 0]})
    assert [round(float(centres[r, 0, 1]), 1) for r in rows] == [2.4, 4.0]
    assert region.sum() == int(((centres[..., 0].abs() <= 30) & (centres[..., 1].abs() <= 15)).sum())


def test_distance_to_polylines_by_hand() -> None:
    lines = torch.tensor([[[0.0, 0.0], [10.0, 0.0]]])
    points = torch.tensor([[5.0, 2.0], [-3.0, 4.0], [12.0, 0.0]])
    torch.testing.assert_close(distance_to_polylines(points, lines), torch.tensor([2.0, 5.0, 2.0]))
    assert torch.isinf(distance_to_polylines(points, torch.zeros(0, 2, 2))).all()


def test_the_head_trains_only_when_weighted_and_its_loss_reaches_the_fused_map_channels() -> None:
    torch.manual_seed(0)
    assert PerceptionModel(preset("tiny")).bev_segmentation is None
    config = with_overrides(preset("tiny"), ["bev_segmentation.weight=1.0"])
    model = PerceptionModel(config).train()
    batch = make_batch(config)
    output = model(ModelInputs.from_batch(batch))
    assert output.segmentation_logits is not None and output.segmentation_logits.shape == (2, 3, 32, 32)
    targets = Targets.from_batch(batch, config)
    assert float(total_loss(output, targets, config).parts["bev_seg"]) > 0
    seg = bev_segmentation_loss(output.segmentation_logits, targets, config)
    fuse = model.fuser.fuse[0]
    assert isinstance(fuse, torch.nn.Conv2d)
    camera_channels = config.lss.channels
    grad = torch.autograd.grad(seg, fuse.weight)[0]
    assert grad[:, camera_channels:].abs().sum() > 0  # the map channels of the fusing conv learn from it
    model.eval()
    assert model(ModelInputs.from_batch(batch)).segmentation_logits is None
    with pytest.raises(Exception, match="half width"):
        with_overrides(preset("tiny"), ["bev_segmentation.half_width_cells=0"])
