"""Loss functions against hand-computed values."""

from __future__ import annotations

import math

import torch

from priormap_perception.model.losses import gaussian_focal, sigmoid_focal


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
