"""Box-query denoising: the noised copies, their targets, the attention mask and the loss."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from priormap_perception.model.anchors import COS_YAW, SIN_YAW, VZ, X, Z
from priormap_perception.model.config import DetectionHeadConfig
from priormap_perception.model.denoising import BACKGROUND, IGNORE, make_denoising
from priormap_perception.model.heads.detection import DetectionLayerOutput, DetectionOutput
from priormap_perception.model.losses import BOX_REG_WEIGHTS, Targets, denoising_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.presets import preset

from .fixtures import make_batch

SCALE = DetectionHeadConfig().dn_noise_scale


def boxes_at(centres: list[tuple[float, float]]) -> torch.Tensor:
    """(M, 10) encoded boxes of 4.5 x 1.9 x 1.6 m cars at these x, y, heading along x."""
    out = torch.zeros(len(centres), 10)
    for i, (x, y) in enumerate(centres):
        out[i] = torch.tensor([x, y, 0.8, 1.9, 4.5, 1.6, 0.0, 1.0, 0.0, 0.0])
    out[:, 3:6] = out[:, 3:6].log()
    return out


def test_copies_noise_and_targets() -> None:
    """Positives stay within the scale of their box, negatives leave it, padding and targets line up."""
    config = DetectionHeadConfig(num_dn_groups=3, max_dn_gt=4)
    far = [(-40.0 + 12.0 * i, 30.0) for i in range(3)]  # well apart: no negative lands on another box
    boxes = (boxes_at(far), boxes_at([(10.0, -10.0)]))
    labels = (torch.tensor([0, 1, 2]), torch.tensor([5]))
    dn = make_denoising(boxes, labels, config, torch.Generator().manual_seed(0))
    assert dn is not None
    m = 3  # the largest sample's box count, under max_dn_gt
    assert dn.anchors.shape == (2, 3 * 2 * m, VZ + 1) and dn.num_queries == 18
    labels_g = dn.labels.view(2, 3, 2, m)  # (B, G, pos/neg, M)
    targets_g = dn.box_targets.view(2, 3, 2, m, 10)
    anchors_g = dn.anchors.view(2, 3, 2, m, VZ + 1)
    # Sample 0: every group holds all three boxes as positives, in some order, and three negatives.
    for group in range(3):
        assert sorted(labels_g[0, group, 0].tolist()) == [0, 1, 2]
        assert labels_g[0, group, 1].tolist() == [BACKGROUND] * 3
        gap = (anchors_g[0, group, 0, :, : Z + 1] - targets_g[0, group, 0, :, : Z + 1]).abs()
        assert bool((gap <= torch.tensor(SCALE[: Z + 1])).all())
        # Negatives: at least one scale away from the box they copy along every axis.
        order = labels_g[0, group, 0]  # the positive slot j copies box order[j]; its negative is slot j too
        own = boxes[0][order][:, : Z + 1]
        neg_gap = (anchors_g[0, group, 1, :, : Z + 1] - own).abs()
        assert bool((neg_gap >= torch.tensor(SCALE[: Z + 1]) - 1e-5).all())
    # Sample 1: one box, two padded slots per half; padding costs nothing and is masked as a key.
    assert labels_g[1, :, 0].tolist() == [[5, IGNORE, IGNORE]] * 3
    assert labels_g[1, :, 1, 1:].eq(IGNORE).all()
    assert dn.padding.view(2, 3, 2, m)[1, :, :, 1:].all() and not dn.padding[0].any()
    # Headings stay unit vectors, vz is zero.
    yaw = dn.anchors[..., SIN_YAW : COS_YAW + 1].norm(dim=-1)
    assert torch.allclose(yaw, torch.ones_like(yaw)) and bool((dn.anchors[..., VZ] == 0).all())


def test_negative_on_another_box_is_ignored_and_limits_hold() -> None:
    """A negative that lands within one scale of another box in x and y is not taught background."""
    config = DetectionHeadConfig(num_dn_groups=8, max_dn_gt=2)
    # Boxes 3 m apart diagonally: a negative pushed 2-4 m along x and y often lands near a neighbour.
    boxes = (boxes_at([(0.0, 0.0), (3.0, 3.0), (-3.0, 3.0), (3.0, -3.0)]),)
    dn = make_denoising(boxes, (torch.tensor([0, 0, 0, 0]),), config, torch.Generator().manual_seed(1))
    assert dn is not None and dn.num_queries == 8 * 2 * 2  # max_dn_gt caps the slots
    negatives = dn.labels.view(1, 8, 2, 2)[0, :, 1].flatten()
    centres = dn.anchors.view(1, 8, 2, 2, VZ + 1)[0, :, 1, :, :2].reshape(-1, 2)  # x, y
    near = ((centres[:, None] - boxes[0][None, :, :2]).abs() <= torch.tensor(SCALE[:2])).all(-1).any(-1)
    assert near.any() and (~near).any()  # the seed exercises both cases
    assert torch.equal(negatives == IGNORE, near)
    assert make_denoising((torch.zeros(0, 10),), (torch.zeros(0, dtype=torch.long),), config) is None
    off = dataclasses.replace(config, num_dn_groups=0)
    assert make_denoising(boxes, (torch.tensor([0, 0, 0, 0]),), off) is None
    with pytest.raises(ValueError, match="dn_noise_scale"):
        DetectionHeadConfig(dn_noise_scale=(1.0, 2.0))


def test_attention_mask_hides_groups_from_each_other_and_from_the_anchors() -> None:
    config = DetectionHeadConfig(num_dn_groups=2, max_dn_gt=1)
    dn = make_denoising((boxes_at([(5.0, 5.0)]),), (torch.tensor([0]),), config)
    assert dn is not None
    mask = dn.attention_mask(num_normal=3)  # 3 anchors, then groups of 2 queries: [3, 4], [5, 6]
    allowed = (~mask).int().tolist()
    assert allowed == [
        [1, 1, 1, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 0, 0],
        [1, 1, 1, 1, 1, 0, 0],
        [1, 1, 1, 1, 1, 0, 0],
        [1, 1, 1, 0, 0, 1, 1],
        [1, 1, 1, 0, 0, 1, 1],
    ]
    assert dn.key_padding(3).shape == (1, 7) and not dn.key_padding(3).any()


def test_denoising_leaves_the_normal_queries_unchanged_and_trains() -> None:
    """With the queries added, the anchors' outputs are the same as without; the new losses are positive."""
    torch.manual_seed(0)
    model = PerceptionModel(preset("tiny"))
    model.eval()  # no dropout, fixed BatchNorm statistics: the two passes must agree
    cfg = model.config
    first = make_batch(cfg, seed=1)
    second = dataclasses.replace(make_batch(cfg, seed=2), timestamps_ns=first.timestamps_ns + 500_000_000)
    targets = Targets.from_batch(second, cfg)
    dn = make_denoising(targets.boxes, targets.box_labels, cfg.detection, torch.Generator().manual_seed(0))
    assert dn is not None
    # A stream's first frame: every anchor keeps its slot, so the outputs compare position by position.
    start = ModelInputs.from_batch(second)
    plain, noised = model(start), model(start, dn=dn)
    # Tolerances cover float noise from the longer attention rows (masked keys still enter the sums).
    for a, b in zip(plain.detection.layers, noised.detection.layers, strict=True):
        assert torch.allclose(a.cls_logits, b.cls_logits, rtol=1e-4, atol=1e-4)
        assert torch.allclose(a.boxes, b.boxes, rtol=1e-4, atol=1e-4)
    # A continuing frame: the instance bank reorders anchors by confidence, where near ties may swap
    # places between the two passes, so compare the sorted confidences.
    with torch.no_grad():
        memory = model(ModelInputs.from_batch(first)).memory
    inputs = ModelInputs.from_batch(second, continues=torch.tensor([True, True]))
    plain, noised = model(inputs, memory), model(inputs, memory, dn=dn)

    def confidences(out: DetectionOutput) -> torch.Tensor:
        return out.final.cls_logits.sigmoid().amax(dim=-1).sort(dim=1).values  # (B, A)

    assert torch.allclose(confidences(plain.detection), confidences(noised.detection), atol=1e-4)
    assert len(noised.detection.denoising) == cfg.detection.decoder.num_layers
    assert noised.detection.denoising[0].boxes.shape == (2, dn.num_queries, VZ + 1)
    parts = denoising_loss(noised.detection, cfg.detection)
    assert float(parts["det_dn_cls"].detach()) > 0 and float(parts["det_dn_box"].detach()) > 0
    assert set(denoising_loss(plain.detection, cfg.detection)) == {"det_dn_cls", "det_dn_box"}
    (parts["det_dn_cls"] + parts["det_dn_box"]).backward()
    assert model.detection.refine[0].reg[-1].weight.grad is not None


def test_denoising_box_loss_by_hand() -> None:
    """Perfect positives cost nothing; one positive 1 m off in x costs box_weight x 2 x 1 m / positives."""
    config = DetectionHeadConfig(num_dn_groups=1, max_dn_gt=2, num_classes=3)
    dn = make_denoising((boxes_at([(0.0, 0.0), (20.0, 0.0)]),), (torch.tensor([0, 2]),), config)
    assert dn is not None and int(dn.positive.sum()) == 2
    boxes = torch.zeros(1, dn.num_queries, VZ + 1)
    boxes[..., :10] = dn.box_targets
    logits = torch.full((1, dn.num_queries, 3), -20.0)
    logits[0, dn.positive[0], dn.labels[0, dn.positive[0]]] = 20.0
    normal = DetectionLayerOutput(torch.zeros(1, 4, 3), torch.zeros(1, 4, VZ + 1), torch.zeros(1, 4, 2))
    perfect = DetectionLayerOutput(logits, boxes, torch.zeros(1, dn.num_queries, 2))
    out = DetectionOutput((normal,), (perfect,), dn)
    parts = denoising_loss(out, config)
    assert float(parts["det_dn_box"]) == pytest.approx(0.0, abs=1e-6)
    assert float(parts["det_dn_cls"]) == pytest.approx(0.0, abs=1e-6)
    shifted = boxes.clone()
    first = int(torch.nonzero(dn.positive[0])[0])
    shifted[0, first, X] += 1.0
    out = DetectionOutput((normal,), (DetectionLayerOutput(logits, shifted, perfect.quality),), dn)
    expected = config.box_weight * BOX_REG_WEIGHTS[X] * 1.0 / 2
    assert float(denoising_loss(out, config)["det_dn_box"]) == pytest.approx(expected, rel=1e-5)
