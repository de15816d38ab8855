"""The map BEV, the camera BEV and the heads' BEV sampler agree on where every cell is.

A BEV cell (row r, column c) covers x in [x0 + c s, x0 + (c + 1) s), y likewise, with its centre in the
middle. The sampler reads cell (r, c) at full weight exactly at that centre, LSS pools a frustum point
into the cell that contains it, and the map encoder must put a prior point, and a cell filled with
points, into that same cell and no other.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias

from priormap_perception.model.config import ModelConfig
from priormap_perception.model.deform import project_to_bev
from priormap_perception.model.lss import LiftSplat
from priormap_perception.model.map_encoder import MapEncoder
from priormap_perception.model.presets import preset

PRESETS = ("tiny", "tiny-fine", "small")


def _centre(config: ModelConfig, row: int, col: int) -> tuple[float, float]:
    sx, sy = config.grid.cell_m
    return config.grid.x_range_m[0] + (col + 0.5) * sx, config.grid.y_range_m[0] + (row + 0.5) * sy


def _active_cells(encoder: MapEncoder, xy: torch.Tensor, point_channels: int) -> set[tuple[int, int]]:
    """(row, col) of every map-BEV cell the points reach, through the sparse stages (before `to_bev`)."""
    points = torch.zeros(1, len(xy), 3 + point_channels)
    points[0, :, :2] = xy
    points[0, :, 2] = 0.1
    points[0, :, 3] = 1.0
    voxels = encoder.voxelizer(points, torch.ones(1, len(xy), dtype=torch.bool))
    with torch.no_grad():
        dense = encoder.encoder(voxels)  # (1, C, S, S)
    rows, cols = torch.nonzero(dense[0].abs().sum(0) > 0, as_tuple=True)
    return set(zip(rows.tolist(), cols.tolist(), strict=True))


@pytest.mark.parametrize("name", PRESETS)
def test_the_map_encoder_puts_points_and_filled_cells_in_their_own_cell(name: str) -> None:
    config = preset(name)
    assert config.map_encoder is not None
    torch.manual_seed(0)
    encoder = MapEncoder(config.map_encoder, config.grid).eval()
    channels = config.map_encoder.point_channels
    sx, sy = config.grid.cell_m
    size = config.grid.size
    for row, col in ((size // 2, size // 2), (3, size - 5), (size - 2, 1)):
        x, y = _centre(config, row, col)
        corners = torch.tensor([[x + dx * sx, y + dy * sy] for dx in (-0.49, 0.49) for dy in (-0.49, 0.49)])
        for xy in corners:
            assert _active_cells(encoder, xy[None], channels) == {(row, col)}
        ticks = torch.linspace(-0.49, 0.49, 8)
        filled = torch.stack(torch.meshgrid(ticks * sx + x, ticks * sy + y, indexing="xy"), -1).view(-1, 2)
        assert _active_cells(encoder, filled, channels) == {(row, col)}


@pytest.mark.parametrize("name", PRESETS)
def test_the_sampler_reads_a_cell_at_its_centre_and_lss_pools_into_it(name: str) -> None:
    config = preset(name)
    size = config.grid.size
    row, col = 5, size - 7
    x, y = _centre(config, row, col)
    bev = torch.zeros(1, 1, size, size)
    bev[0, 0, row, col] = 1.0
    uv, valid = project_to_bev(torch.tensor([[[[x, y, 0.0]]]]), config.grid)
    assert bool(valid.all())
    read = F.grid_sample(bev, uv[:, :, 0] * 2 - 1, mode="bilinear", align_corners=False)
    assert float(read) == pytest.approx(1.0, abs=1e-5)

    # A camera at the cell's centre looking down x: its frustum points on the optical axis at depth d lie
    # at (x + d, y); the pooling plan must put each into the cell that contains it.
    lss = LiftSplat(config.fpn.channels, config.lss, config.grid, config.image_hw)
    h, w = config.image_hw
    k = torch.tensor([[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]])
    ego_T_cam = torch.eye(4)
    ego_T_cam[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ego_T_cam[:3, 3] = torch.tensor([x, y, 0.0])
    points = lss.geometry(k[None, None], ego_T_cam[None, None])[0, 0]  # (D, h, w, 3)
    plan = lss.plan(k[None, None], ego_T_cam[None, None])
    flat = points.reshape(-1, 3)
    sx, sy = config.grid.cell_m
    expected_col = torch.floor((flat[plan.ranks_depth, 0] - config.grid.x_range_m[0]) / sx).long()
    expected_row = torch.floor((flat[plan.ranks_depth, 1] - config.grid.y_range_m[0]) / sy).long()
    assert torch.equal(plan.ranks_bev, expected_row * size + expected_col)


def test_lss_places_each_depth_bin_at_its_centre() -> None:
    config = preset("tiny")
    lss = LiftSplat(config.fpn.channels, config.lss, config.grid, config.image_hw)
    lo, _, step = config.lss.depth_range_m
    from priormap_perception.model.lss import depth_targets

    depth = torch.zeros(1, 1, *config.image_hw)
    for i, d in enumerate((1.2, 7.9, 30.0, 58.5)):
        depth[0, 0, 0, 8 * i] = d
    index, valid = depth_targets(depth, config.lss.stride, config.lss)
    labelled = depth[0, 0, 0, ::8][: index.shape[-1]]
    bins = index[0, 0, 0][valid[0, 0, 0]]
    centres = lss.depth_bins_m[bins]
    assert torch.all((centres - labelled[labelled > 0]).abs() <= step / 2 + 1e-6)
    assert float(lss.depth_bins_m[0]) == pytest.approx(lo + step / 2)
