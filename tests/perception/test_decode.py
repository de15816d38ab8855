"""Box decoding at inference: the centerness power and the per-class circle suppression."""

from __future__ import annotations

import math

import pytest
import torch

from priormap_perception.model.decode import decode_detections, suppress_near
from priormap_perception.model.heads.detection import DetectionLayerOutput, DetectionOutput


def _output(
    centres: list[tuple[float, float]], cls: list[list[float]], centerness: list[float]
) -> DetectionOutput:
    """One sample: anchors at `centres` with class probabilities `cls` and centerness probabilities."""
    a = len(centres)
    boxes = torch.zeros(1, a, 11)
    boxes[0, :, :2] = torch.tensor(centres)
    boxes[0, :, 7] = 1.0  # cos(yaw)
    quality = torch.zeros(1, a, 2)
    quality[0, :, 0] = torch.logit(torch.tensor(centerness))
    layer = DetectionLayerOutput(torch.logit(torch.tensor([cls])), boxes, quality)
    return DetectionOutput(layers=(layer,))


def _naive_suppress(xy: list[tuple[float, float]], label: list[int], radius: float) -> list[bool]:
    kept: list[int] = []
    for i, (x, y) in enumerate(xy):
        if not any(label[j] == label[i] and math.dist(xy[j], (x, y)) < radius for j in kept):
            kept.append(i)
    return [i in kept for i in range(len(xy))]


def test_suppression_matches_a_naive_greedy_loop() -> None:
    generator = torch.Generator().manual_seed(0)
    for _ in range(20):
        xy = torch.rand(40, 2, generator=generator) * 6
        label = torch.randint(0, 3, (40,), generator=generator)
        got = suppress_near(xy, label, 1.0).tolist()
        assert got == _naive_suppress([tuple(p) for p in xy.tolist()], label.tolist(), 1.0)
        assert any(not k for k in got)  # the case is not trivial


def test_power_one_is_sparsedrive_and_other_powers_reorder() -> None:
    # anchor 0: likely class, poorly localised; anchor 1: less likely, well localised
    output = _output([(0.0, 0.0), (10.0, 0.0)], [[0.9, 0.01], [0.6, 0.01]], [0.2, 0.9])
    (plain,) = decode_detections(output, 2)
    torch.testing.assert_close(plain.score, torch.tensor([0.6 * 0.9, 0.9 * 0.2]))
    assert plain.center_m[0, 0].item() == 10.0
    (class_only,) = decode_detections(output, 2, quality_power=0.0)
    torch.testing.assert_close(class_only.score, torch.tensor([0.9, 0.6]))
    (sharper,) = decode_detections(output, 2, quality_power=2.0)
    torch.testing.assert_close(sharper.score, torch.tensor([0.6 * 0.81, 0.9 * 0.04]))
    with pytest.raises(ValueError, match="quality_power"):
        decode_detections(output, 2, quality_power=-1.0)


def test_suppression_keeps_the_best_box_per_class_and_radius() -> None:
    centres = [(0.0, 0.0), (0.5, 0.0), (0.25, 0.0), (5.0, 0.0)]
    cls = [[0.9, 0.0], [0.8, 0.0], [0.0, 0.7], [0.6, 0.0]]  # anchor 2 is the other class
    output = _output(centres, cls, [0.5, 0.5, 0.5, 0.5])
    (none,) = decode_detections(output, 4)
    (near,) = decode_detections(output, 4, nms_radius_m=1.0)
    (tight,) = decode_detections(output, 4, nms_radius_m=0.4)
    assert none.center_m[:, 0].tolist() == [0.0, 0.5, 0.25, 5.0]
    assert near.center_m[:, 0].tolist() == [0.0, 0.25, 5.0]  # the 0.5 m duplicate of class 0 goes
    assert near.label.tolist() == [0, 1, 0]
    assert tight.center_m[:, 0].tolist() == [0.0, 0.5, 0.25, 5.0]
    torch.testing.assert_close(near.score, none.score[[0, 2, 3]])
