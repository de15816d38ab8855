"""Loss functions against hand-computed values."""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from priormap_perception.model.anchors import COS_YAW
from priormap_perception.model.config import DetectionHeadConfig
from priormap_perception.model.heads.detection import DetectionLayerOutput, DetectionOutput
from priormap_perception.model.losses import detection_loss, gaussian_focal, sigmoid_focal, varifocal


def test_gaussian_focal_hand_values() -> None:
    logits = torch.zeros(3)
    target = torch.tensor([1.0, 0.0, 0.5])
    got = gaussian_focal(logits, target)
    base = math.log(2.0) * 0.25  # -log(0.5) * 0.5^2
    torch.testing.assert_close(got, torch.tensor([base, base, base * 0.5**4]))


def test_gaussian_focal_is_finite_and_small_when_confidently_right() -> None:
    logits = torch.tensor([100.0, -100.0, 100.0, -100.0])
    target = torch.tensor([1.0, 0.0, 0.0, 1.0])
    got = gaussian_focal(logits, target)
    assert torch.isfinite(got).all()
    assert got[0] < 1e-6 and got[1] < 1e-6  # right and confident
    assert got[2] > 50 and got[3] > 50  # wrong and confident: about |logit|


def test_sigmoid_focal_hand_value() -> None:
    got = sigmoid_focal(torch.zeros(2), torch.tensor([1.0, 0.0]))
    ce = math.log(2.0)
    torch.testing.assert_close(got, torch.tensor([0.25 * 0.25 * ce, 0.75 * 0.25 * ce]))


def test_varifocal_hand_values() -> None:
    got = varifocal(torch.zeros(2), torch.tensor([0.6, 0.0]))
    ce = math.log(2.0)  # -log(0.5) against any target
    torch.testing.assert_close(got, torch.tensor([0.6 * ce, 0.75 * 0.25 * ce]))


def _one_object(logit_of_matched: float, cls_target: str) -> torch.Tensor:
    """d(det_cls)/d(logit) of a matched query 0.1 m off its object, beside an unmatched one 20 m off."""
    config = DetectionHeadConfig(num_classes=3, cls_target=cls_target, num_dn_groups=0)  # type: ignore[arg-type]
    gt = torch.zeros(1, 10)
    gt[0, 0], gt[0, COS_YAW] = 10.0, 1.0
    boxes = torch.cat([gt, torch.zeros(1, 1)], dim=1).repeat(2, 1)[None]  # (1, 2, 11)
    boxes[0, 0, 0] += 0.1
    boxes[0, 1, 0] += 20.0
    logits = torch.full((1, 2, 3), -4.0)
    logits[0, 0, 1] = logit_of_matched
    logits.requires_grad_(True)
    layer = DetectionLayerOutput(logits, boxes, torch.zeros(1, 2, 2))
    targets = SimpleNamespace(boxes=[gt], box_labels=[torch.tensor([1])])
    loss = detection_loss(DetectionOutput((layer,)), targets, config)["det_cls"]  # type: ignore[arg-type]
    (grad,) = torch.autograd.grad(loss, logits)
    return grad[0, 0, 1]


def test_the_centerness_target_trains_a_matched_class_score_towards_its_placement() -> None:
    placed = math.exp(-0.1)
    at_its_centerness = math.log(placed / (1 - placed))
    assert abs(float(_one_object(at_its_centerness, "centerness"))) < 1e-6  # already where it should be
    assert float(_one_object(at_its_centerness, "one")) < -1e-3  # SparseDrive's target pushes on to 1
    assert float(_one_object(at_its_centerness + 1.0, "centerness")) > 0  # above its placement: pulled down
