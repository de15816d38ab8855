"""Backbones (VoVNet checkpoint key names and loading, ResNet strides) and Hungarian matching."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from priormap.errors import InvalidArgument, NotFound
from priormap_perception.model.backbones import ResNet, VoVNet, load_backbone_checkpoint
from priormap_perception.model.config import BackboneConfig
from priormap_perception.model.matching import match_boxes, polyline_permutations

SMALL_VOVNET = BackboneConfig(
    stem_channels=(8, 8, 16),
    stage_channels=(8, 8, 8, 8),
    stage_out_channels=(16, 16, 24, 32),
    layers_per_block=2,
    blocks_per_stage=(1, 2, 1, 1),
)


def test_vovnet99_uses_the_public_key_names() -> None:
    keys = set(VoVNet(BackboneConfig()).state_dict())
    for key in (
        "stem.stem_1/conv.weight",
        "stem.stem_3/norm.running_var",
        "stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight",
        "stage2.OSA2_1.concat.OSA2_1_concat/conv.weight",
        "stage4.OSA4_9.ese.fc.bias",
        "stage5.OSA5_3.layers.4.OSA5_3_4/norm.weight",
    ):
        assert key in keys
    assert not any(k.startswith("stage4.OSA4_10") for k in keys)


def test_vovnet_strides_and_checkpoint_report(tmp_path: Path) -> None:
    src = VoVNet(SMALL_VOVNET)
    outs = src(torch.zeros(1, 3, 64, 96))
    assert [tuple(o.shape[1:]) for o in outs] == [(16, 16, 24), (16, 8, 12), (24, 4, 6), (32, 2, 3)]
    # A detector checkpoint in FCOS3D style: prefixed backbone keys, a neck key, one key missing.
    state = {f"img_backbone.{k}": v for k, v in src.state_dict().items() if "OSA5_1.ese" not in k}
    state["img_neck.fpn.weight"] = torch.zeros(3)
    path = tmp_path / "fcos3d_vovnet.pth"
    torch.save({"state_dict": state}, path)
    dst = VoVNet(SMALL_VOVNET)
    report = load_backbone_checkpoint(dst, path)
    assert report.unexpected == ("img_neck.fpn.weight",)
    assert report.missing == ("stage5.OSA5_1.ese.fc.bias", "stage5.OSA5_1.ese.fc.weight")
    torch.testing.assert_close(
        dst.state_dict()["stem.stem_1/conv.weight"], src.state_dict()["stem.stem_1/conv.weight"]
    )
    with pytest.raises(NotFound):
        load_backbone_checkpoint(dst, tmp_path / "none.pth")
    torch.save({"other": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(InvalidArgument):
        load_backbone_checkpoint(dst, tmp_path / "bad.pth")


def test_resnet_variants() -> None:
    basic = ResNet(
        BackboneConfig(
            arch="resnet",
            stem_channels=(8, 8, 8),
            stage_channels=(8, 16, 32, 64),
            blocks_per_stage=(2, 2, 2, 2),
        )
    )
    assert [tuple(o.shape[1:]) for o in basic(torch.zeros(1, 3, 64, 64))] == [
        (8, 16, 16),
        (16, 8, 8),
        (32, 4, 4),
        (64, 2, 2),
    ]
    bottle = ResNet(
        BackboneConfig(
            arch="resnet",
            resnet_block="bottleneck",
            stem_channels=(8, 8, 8),
            stage_channels=(4, 8, 8, 8),
            blocks_per_stage=(1, 1, 1, 1),
        )
    )
    assert bottle.out_channels == (16, 32, 32, 32)
    assert "layers.0.0.conv3.weight" in bottle.state_dict()


def test_box_matching_recovers_the_permutation() -> None:
    gt = torch.tensor(
        [
            [10.0, 0, 0, 0.5, 1.5, 0.4, 0, 1, 0, 0],
            [-5.0, 3, 0, 0.6, 1.2, 0.5, 1, 0, 0, 0],
            [0.0, 20, 1, 0.1, 0.2, 0.3, 0, 1, 0, 0],
        ]
    )
    labels = torch.tensor([0, 1, 2])
    preds = torch.zeros(5, 11)
    preds[[4, 0, 2], :10] = gt + 0.05
    logits = torch.full((5, 3), -3.0)
    rows, cols = match_boxes(logits, preds, gt, labels, 2.0, 0.25)
    assert dict(zip(cols.tolist(), rows.tolist(), strict=True)) == {0: 4, 1: 0, 2: 2}


def test_polyline_permutations() -> None:
    open_line = torch.stack([torch.linspace(0, 1, 5), torch.zeros(5)], -1)
    square = torch.tensor([[0.0, 0], [1, 0], [1, 1], [0, 1], [0, 0]])
    perms, mask = polyline_permutations(torch.stack([open_line, square]))
    assert perms.shape == (2, 8, 5, 2)
    assert mask.sum(1).tolist() == [2, 8]
    torch.testing.assert_close(perms[0, 1], open_line.flip(0))
    assert all(torch.equal(perms[1, r, 0], perms[1, r, -1]) for r in range(8))  # shifted rings stay closed
    assert len({tuple(perms[1, r].flatten().tolist()) for r in range(8)}) == 8
