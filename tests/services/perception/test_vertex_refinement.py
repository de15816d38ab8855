"""The map head's point-level refinement reads the BEV under each vertex, and only there."""

from __future__ import annotations

import dataclasses

import torch

from priormap_perception.model.heads.mapping import VertexRefinement
from priormap_perception.model.model import PerceptionModel
from priormap_perception.model.presets import preset


def _refinement() -> tuple[VertexRefinement, float]:
    grid = preset("tiny").grid
    torch.manual_seed(0)
    return VertexRefinement(8, 3, grid), (grid.x_range_m[1] - grid.x_range_m[0]) / grid.size


def test_it_starts_near_zero_so_the_head_starts_as_sparsedrives() -> None:
    refine, _ = _refinement()
    bev = torch.randn(1, 8, 32, 32)
    out = refine(bev, torch.randn(1, 4, 3, 2) * 20, torch.randn(1, 4, 8))
    assert out.shape == (1, 4, 3, 2) and out.abs().max() < 0.01  # metres


def test_each_vertex_reads_the_bev_where_it_stands() -> None:
    refine, cell = _refinement()
    torch.nn.init.normal_(refine.mlp[-1].weight)
    points = torch.tensor([[[[-20.0, 0.0], [0.0, 0.0], [20.0, 10.0]]]])  # (1, 1, 3, 2), cells apart
    feature = torch.randn(1, 1, 8)
    bev = torch.zeros(1, 8, 32, 32)
    before = refine(bev, points, feature)
    column = int((20.0 - (-16 * cell)) // cell)  # the cell under the third vertex
    row = int((10.0 - (-16 * cell)) // cell)
    bev[0, :, row - 1 : row + 2, column - 1 : column + 2] = torch.randn(8, 3, 3)
    after = refine(bev, points, feature)
    moved = (after - before).abs().sum(-1)[0, 0]
    assert moved[2] > 1e-3 and moved[0] == 0 and moved[1] == 0
    outside = refine(bev, torch.full((1, 1, 3, 2), 1e4), feature)  # off the grid: zero samples
    assert torch.isfinite(outside).all()


def test_the_config_switch_builds_one_per_decoder_layer() -> None:
    config = preset("tiny")
    mapping = dataclasses.replace(config.mapping, vertex_refinement=True)
    model = PerceptionModel(dataclasses.replace(config, mapping=mapping))
    assert model.mapping.vertex is not None and len(model.mapping.vertex) == mapping.decoder.num_layers
    off = dataclasses.replace(config.mapping, vertex_refinement=False)
    assert PerceptionModel(dataclasses.replace(config, mapping=off)).mapping.vertex is None
    assert preset("small").mapping.vertex_refinement and preset("small").mapping.decoder.num_layers == 6
