"""Perspective heatmap targets and head: projection, spread, classes, the loss and the model's wiring."""

from __future__ import annotations

import math

import pytest
import torch

from priormap.errors import InvalidArgument
from priormap_perception.model.config import PerspectiveConfig
from priormap_perception.model.config_io import with_overrides
from priormap_perception.model.deform import Cameras, project_to_images
from priormap_perception.model.losses import Targets, perspective_loss, total_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.perspective import box_corners, heatmap_targets
from priormap_perception.model.presets import preset

from .fixtures import make_batch, ring_cameras

HW = (64, 96)
CAR_WLH = (1.9, 4.5, 1.6)


def forward_camera() -> tuple[torch.Tensor, torch.Tensor]:
    """(1, 1, 3, 3) intrinsics and (1, 1, 4, 4) ego_T_cam of one camera 1.6 m up, looking along ego +x."""
    k = torch.tensor([[48.0, 0.0, 48.0], [0.0, 48.0, 32.0], [0.0, 0.0, 1.0]])
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam xyz -> ego
    pose[2, 3] = 1.6
    return k[None, None], pose[None, None]


def encode(centres: list[tuple[float, float, float]], yaw: float = 0.0) -> torch.Tensor:
    """(M, 10) encoded cars at `centres`."""
    rows = [[*c, *(math.log(v) for v in CAR_WLH), math.sin(yaw), math.cos(yaw), 0.0, 0.0] for c in centres]
    return torch.tensor(rows)


def targets_of(
    boxes: torch.Tensor, labels: list[int], config: PerspectiveConfig | None = None
) -> torch.Tensor:
    k, pose = forward_camera()
    cfg = config or PerspectiveConfig(weight=1.0)
    return heatmap_targets([boxes], [torch.tensor(labels)], k, pose, HW, 3, cfg)[0, 0]  # (K, h, w)


def test_a_box_ahead_peaks_at_its_projected_centre_in_its_class_only() -> None:
    heat = targets_of(encode([(20.0, 0.0, 1.6)]), [2])  # projects to pixel (48, 32): cell (6, 4) at stride 8
    assert heat.shape == (3, 8, 12)
    assert float(heat[2, 4, 6]) == 1.0 and int(heat.eq(1.0).sum()) == 1
    assert float(heat[:2].abs().sum()) == 0.0
    assert 0.0 < float(heat[2, 4, 7]) < 1.0 and float(heat[2, 0, 0]) < 1e-6  # decays away from the peak


def test_boxes_behind_outside_or_too_near_give_nothing() -> None:
    behind, aside = encode([(-20.0, 0.0, 1.6)]), encode([(20.0, 30.0, 1.6)])  # aside: u = -24 px
    near = encode([(0.5, 0.0, 1.6)])
    for boxes in (behind, aside, near):
        assert float(targets_of(boxes, [0]).sum()) == 0.0
    # no boxes at all
    assert float(targets_of(torch.zeros(0, 10), []).sum()) == 0.0


def test_the_spread_follows_the_projected_extent_and_classes_take_the_max() -> None:
    cfg = PerspectiveConfig(weight=1.0, min_sigma_cells=0.05)
    near = targets_of(encode([(8.0, 0.0, 1.6)]), [0], cfg)
    far = targets_of(encode([(20.0, 0.0, 1.6)]), [0], cfg)
    assert float(near[0, 4, 7]) > 10 * float(far[0, 4, 7])  # a near car covers more cells
    # turned 90 degrees, the car's 4.5 m length lies across the line of sight: a wider spread in u
    turned = targets_of(encode([(8.0, 0.0, 1.6)], yaw=math.pi / 2), [0], cfg)
    assert float(turned[0, 4, 7]) > float(near[0, 4, 7])
    both = targets_of(encode([(8.0, 0.0, 1.6), (20.0, -4.0, 1.6)]), [0, 0], cfg)
    assert torch.equal(both[0], torch.maximum(near[0], targets_of(encode([(20.0, -4.0, 1.6)]), [0], cfg)[0]))


def test_peaks_land_where_the_heads_project_the_centres() -> None:
    """The targets and the deformable sampling agree on where a box centre is, on a 7-camera ring."""
    cfg = PerspectiveConfig(weight=1.0, stride=4)
    k, pose = ring_cameras(1, 7, HW)
    g = torch.Generator().manual_seed(3)
    angle = torch.rand(12, generator=g) * 2 * math.pi
    radius = 5 + torch.rand(12, generator=g) * 30
    centres = [(float(r * a.cos()), float(r * a.sin()), 0.8) for r, a in zip(radius, angle, strict=True)]
    boxes = encode(centres)
    heat = heatmap_targets([boxes], [torch.zeros(12, dtype=torch.long)], k, pose, HW, 1, cfg)[0, :, 0]
    uv, valid = project_to_images(boxes[None, :, None, :3], Cameras(k, pose, HW))  # (1, M, N, 1, 2)
    expected = set()
    for m in range(12):
        for n in range(7):
            if valid[0, m, n, 0]:
                col, row = (uv[0, m, n, 0] * torch.tensor([HW[1], HW[0]]) / 4).floor().long().tolist()
                expected.add((n, row, col))
    found = {tuple(i) for i in heat.eq(1.0).nonzero().tolist()}
    assert expected and found == expected


def test_box_corners_follow_size_and_heading() -> None:
    lwh = torch.tensor([[CAR_WLH[1], CAR_WLH[0], CAR_WLH[2]]])
    corners = box_corners(torch.tensor([[1.0, 2.0, 0.8]]), lwh, torch.tensor([math.pi / 2]))[0]
    assert torch.allclose(corners.amin(0), torch.tensor([1.0 - 0.95, 2.0 - 2.25, 0.0]), atol=1e-5)
    assert torch.allclose(corners.amax(0), torch.tensor([1.0 + 0.95, 2.0 + 2.25, 1.6]), atol=1e-5)


def test_the_loss_is_low_for_the_right_logits_and_normalised_by_peaks() -> None:
    heat = targets_of(encode([(20.0, 0.0, 1.6), (10.0, 3.0, 1.6)]), [0, 1])[None, None]
    right = torch.where(heat.eq(1.0), 12.0, -12.0)
    start = torch.full_like(heat, -math.log(99.0))
    assert float(perspective_loss(right, heat, 1.0)) < 0.01 < float(perspective_loss(start, heat, 1.0))
    once = float(perspective_loss(start, heat, 1.0))
    assert float(perspective_loss(start, heat, 2.0)) == pytest.approx(2 * once)


def test_the_model_builds_the_head_only_when_weighted() -> None:
    assert preset("tiny").perspective.weight == 1.0 and preset("paper").perspective.weight == 0.0
    plain = with_overrides(preset("tiny:no-prior"), ["perspective.weight=0"])
    assert PerceptionModel(plain).perspective is None
    cfg = with_overrides(preset("tiny:no-prior"), ["perspective.stride=16"])
    torch.manual_seed(0)
    model = PerceptionModel(cfg)
    batch = make_batch(cfg, prior=False)
    out = model(ModelInputs.from_batch(batch))
    assert out.heatmap_logits is not None and out.heatmap_logits.shape == (2, 7, 26, 4, 6)
    targets = Targets.from_batch(batch, cfg)
    assert targets.heatmap is not None and targets.heatmap.shape == out.heatmap_logits.shape
    assert int(targets.heatmap.eq(1.0).sum()) > 0
    losses = total_loss(out, targets, cfg)
    assert float(losses.parts["perspective"]) > 0
    losses.total.backward()
    head = [p.grad for p in model.perspective.parameters()] if model.perspective else []
    assert head and all(g is not None and bool(g.abs().sum() > 0) for g in head)
    model.eval()
    assert model(ModelInputs.from_batch(batch)).heatmap_logits is None  # inference skips the head
    plain_out = PerceptionModel(plain)(ModelInputs.from_batch(batch))
    assert plain_out.heatmap_logits is None
    assert "perspective" not in total_loss(plain_out, Targets.from_batch(batch, plain), plain).parts
    with pytest.raises(ValueError, match="perspective head"):
        total_loss(plain_out, Targets.from_batch(batch, plain), cfg)


def test_bad_settings_are_refused() -> None:
    for kwargs in ({"weight": -1.0}, {"min_sigma_cells": 0.0}, {"min_depth_m": 0.0}):
        with pytest.raises(InvalidArgument):
            PerspectiveConfig(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(InvalidArgument, match="expected one of"):
        with_overrides(preset("tiny"), ["perspective.stride=6"])
