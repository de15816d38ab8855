"""Box decoding at inference: the centerness power, the per-class circle suppression and its clusters."""

from __future__ import annotations

import math

import pytest
import torch

from priormap.errors import InvalidArgument
from priormap_perception.model.decode import BoxDecoding, cluster_near, decode_detections, suppress_near
from priormap_perception.model.heads.detection import DetectionLayerOutput, DetectionOutput


def _output(
    centres: list[tuple[float, float]],
    cls: list[list[float]],
    centerness: list[float],
    length_m: list[float] | None = None,
) -> DetectionOutput:
    """One sample: anchors at `centres` with class probabilities `cls`, centerness probabilities and
    lengths (width 1 m)."""
    a = len(centres)
    boxes = torch.zeros(1, a, 11)
    boxes[0, :, :2] = torch.tensor(centres)
    boxes[0, :, 4] = torch.tensor(length_m or [1.0] * a).log()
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
    (class_only,) = decode_detections(output, 2, decoding=BoxDecoding(quality_power=0))
    torch.testing.assert_close(class_only.score, torch.tensor([0.9, 0.6]))
    (sharper,) = decode_detections(output, 2, decoding=BoxDecoding(quality_power=2))
    torch.testing.assert_close(sharper.score, torch.tensor([0.6 * 0.81, 0.9 * 0.04]))
    for bad in ({"quality_power": -1.0}, {"nms_radius_m": math.nan}, {"nms_size_scale": math.inf}):
        with pytest.raises(InvalidArgument, match=next(iter(bad))):
            BoxDecoding(**bad)


def test_more_pairs_score_a_second_class_of_an_anchor_and_leave_the_first_ranking_alone() -> None:
    # two cars the model is sure of; the first is also, less likely, a box truck (class 1)
    output = _output([(0.0, 0.0), (10.0, 0.0)], [[0.9, 0.3], [0.8, 0.01]], [1.0, 1.0])
    (two,) = decode_detections(output, 2)
    (three,) = decode_detections(output, 2, decoding=BoxDecoding(max_boxes=3))
    assert two.label.tolist() == [0, 0] and three.label.tolist() == [0, 0, 1]
    torch.testing.assert_close(three.score[:2], two.score)  # class 0's boxes, scores and order unchanged
    assert three.center_m[2, 0].item() == 0.0  # the truck is the first anchor's box
    (every,) = decode_detections(output, 2, decoding=BoxDecoding(max_boxes=100))
    assert len(every.score) == 4  # at most every (anchor, class) pair
    for bad in (-1, 2.5, True):
        with pytest.raises(InvalidArgument, match="max_boxes"):
            BoxDecoding(max_boxes=bad)  # type: ignore[arg-type]


def test_each_box_joins_the_first_better_kept_box_of_its_class() -> None:
    xy = torch.tensor([[0.0, 0.0], [0.8, 0.0], [1.6, 0.0], [0.4, 0.0], [0.2, 0.0]])
    label = torch.tensor([0, 0, 0, 0, 1])
    # box 1 joins 0; box 2 is 1.6 m from 0 and 0.8 m from 1, which is not kept: box 2 stays
    assert cluster_near(xy, label, 1.0).tolist() == [0, 0, 2, 0, 4]


def test_fused_centres_and_votes_follow_the_suppressed_boxes() -> None:
    # two boxes of one car, 0.6 m apart, and a lone box of another car 10 m off
    centres = [(0.0, 0.0), (0.6, 0.0), (10.0, 0.0)]
    output = _output(centres, [[0.6], [0.3], [0.5]], [1.0, 1.0, 1.0])
    (plain,) = decode_detections(output, 3, decoding=BoxDecoding(nms_radius_m=1))
    assert plain.center_m[:, 0].tolist() == [0.0, 10.0]
    (fused,) = decode_detections(output, 3, decoding=BoxDecoding(nms_radius_m=1, fuse_centers=1))
    torch.testing.assert_close(fused.center_m[:, 0], torch.tensor([0.2, 10.0]))  # (0.6*0 + 0.3*0.6) / 0.9
    torch.testing.assert_close(fused.score, plain.score)
    (half,) = decode_detections(output, 3, decoding=BoxDecoding(nms_radius_m=1, fuse_centers=0.5))
    torch.testing.assert_close(half.center_m[0, 0], torch.tensor(0.1))
    (voted,) = decode_detections(output, 3, decoding=BoxDecoding(nms_radius_m=1, vote=1))
    # a noisy-or of the pair; the lone box unchanged
    torch.testing.assert_close(voted.score, torch.tensor([1 - 0.4 * 0.7, 0.5]))
    assert voted.center_m[:, 0].tolist() == [0.0, 10.0]
    # a vote can reorder: the lone box outranks a pair once the pair is weak
    weak = _output(centres, [[0.45], [0.1], [0.5]], [1.0, 1.0, 1.0])
    (reordered,) = decode_detections(weak, 3, decoding=BoxDecoding(nms_radius_m=1, vote=1))
    assert reordered.center_m[:, 0].tolist() == [0.0, 10.0]  # 1 - 0.55 * 0.9 = 0.505 > 0.5
    (half_vote,) = decode_detections(weak, 3, decoding=BoxDecoding(nms_radius_m=1, vote=0.5))
    assert half_vote.center_m[:, 0].tolist() == [10.0, 0.0]  # 1 - 0.55 * 0.95 = 0.4775 < 0.5
    for bad in ({"fuse_centers": 1.5}, {"vote": -0.1}, {"vote": math.nan}):
        with pytest.raises(InvalidArgument, match=next(iter(bad))):
            BoxDecoding(**bad)


def test_suppression_keeps_the_best_box_per_class_and_radius() -> None:
    centres = [(0.0, 0.0), (0.5, 0.0), (0.25, 0.0), (5.0, 0.0)]
    cls = [[0.9, 0.0], [0.8, 0.0], [0.0, 0.7], [0.6, 0.0]]  # anchor 2 is the other class
    output = _output(centres, cls, [0.5, 0.5, 0.5, 0.5])
    (none,) = decode_detections(output, 4)
    (near,) = decode_detections(output, 4, decoding=BoxDecoding(nms_radius_m=1))
    (tight,) = decode_detections(output, 4, decoding=BoxDecoding(nms_radius_m=0.4))
    assert none.center_m[:, 0].tolist() == [0.0, 0.5, 0.25, 5.0]
    assert near.center_m[:, 0].tolist() == [0.0, 0.25, 5.0]  # the 0.5 m duplicate of class 0 goes
    assert near.label.tolist() == [0, 1, 0]
    assert tight.center_m[:, 0].tolist() == [0.0, 0.5, 0.25, 5.0]
    torch.testing.assert_close(near.score, none.score[[0, 2, 3]])


def test_a_size_scaled_radius_follows_the_better_box() -> None:
    # a 10 m bus at 0 m with a duplicate 3 m ahead; a 1 m object at 20 m with a neighbour 0.75 m off
    centres = [(0.0, 0.0), (20.0, 0.0), (3.0, 0.0), (20.75, 0.0)]
    output = _output(centres, [[0.9], [0.8], [0.7], [0.6]], [0.5] * 4, [10.0, 1.0, 10.0, 1.0])
    (scaled,) = decode_detections(output, 4, decoding=BoxDecoding(nms_size_scale=1))
    assert scaled.center_m[:, 0].tolist() == [0.0, 20.0, 20.75]  # within 5 m of the bus, not 0.5 m of it
    (floor,) = decode_detections(output, 4, decoding=BoxDecoding(nms_size_scale=1, nms_radius_m=1))
    assert floor.center_m[:, 0].tolist() == [0.0, 20.0]
    torch.testing.assert_close(scaled.size_lwh_m[:, 0], torch.tensor([10.0, 1.0, 1.0]))


def test_the_service_runs_the_decoding_of_its_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    import numpy as np
    from pydantic import ValidationError

    from priormap.geometry import SE3
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.serving.frames import FrameInput
    from priormap_perception.serving.main import box_decoding
    from priormap_perception.serving.runner import ModelRunner
    from priormap_perception.serving.settings import load_settings

    monkeypatch.setenv("PRIORMAP_PERCEPTION_BOX_NMS_RADIUS_M", "4")
    settings = load_settings()
    assert (settings.box_nms_radius_m, settings.box_quality_power, settings.box_nms_size_scale) == (4, 1, 0)
    monkeypatch.setenv("PRIORMAP_PERCEPTION_BOX_VOTE", "0.5")
    assert box_decoding(load_settings()) == BoxDecoding(nms_radius_m=4, vote=0.5)
    monkeypatch.setenv("PRIORMAP_PERCEPTION_BOX_VOTE", "2")
    with pytest.raises(ValidationError, match="box_vote"):
        load_settings()
    monkeypatch.delenv("PRIORMAP_PERCEPTION_BOX_VOTE")
    monkeypatch.setenv("PRIORMAP_PERCEPTION_BOX_NMS_RADIUS_M", "-1")
    with pytest.raises(ValidationError, match="box_nms_radius_m"):
        load_settings()

    torch.manual_seed(0)
    model = PerceptionModel(preset("tiny:no-prior"))
    h, w = model.config.image_hw
    n = model.config.num_cameras
    rng = np.random.default_rng(0)
    k = np.tile(np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32), (n, 1, 1))
    frame = FrameInput(
        "veh", "log", "SYN", 1, SE3.identity(), rng.integers(0, 255, (n, 3, h, w), dtype=np.uint8), k,
        np.tile(np.eye(4, dtype=np.float32), (n, 1, 1)), False, 0.0,
    )  # fmt: skip
    cpu = torch.device("cpu")
    (plain,) = ModelRunner(model, cpu).run([frame], [None], [None], 0.0)
    (thinned,) = ModelRunner(model, cpu, BoxDecoding(nms_radius_m=30)).run([frame], [None], [None], 0.0)
    assert 0 < len(thinned.score) < len(plain.score) == model.config.detection.num_output
    # what remains is the plain decoding's boxes, none two of one class within 30 m
    assert set(map(tuple, thinned.center_m.round(4).tolist())) <= set(
        map(tuple, plain.center_m.round(4).tolist())
    )
    for c in set(thinned.category):
        xy = torch.from_numpy(thinned.center_m[[i for i, x in enumerate(thinned.category) if x == c], :2])
        assert bool((torch.cdist(xy, xy) + 1e9 * torch.eye(len(xy)) >= 30 - 1e-4).all())
