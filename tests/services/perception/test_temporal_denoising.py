"""Temporal denoising: groups carried to the next frame, re-targeted by track, and their loss."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from priormap.data.dataset import Batch
from priormap_perception.model.anchors import VZ, X
from priormap_perception.model.config import DetectionHeadConfig
from priormap_perception.model.config_io import with_overrides
from priormap_perception.model.denoising import (
    BACKGROUND,
    IGNORE,
    UNTRACKED,
    DenoisingMemory,
    DenoisingQueries,
    carry_denoising,
    make_denoising,
)
from priormap_perception.model.heads.detection import DetectionLayerOutput, DetectionOutput
from priormap_perception.model.losses import Targets, denoising_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.presets import preset

from .fixtures import make_batch
from .test_denoising import boxes_at

SCALE = DetectionHeadConfig().dn_noise_scale
E = 4  # feature width of the hand-built memories


def test_fresh_queries_follow_their_tracks_and_pick_the_groups_to_carry() -> None:
    config = DetectionHeadConfig(num_dn_groups=4, max_dn_gt=3, num_temp_dn_groups=2)
    boxes = (boxes_at([(-30.0, 30.0), (0.0, 30.0), (30.0, 30.0)]),)
    ids = (torch.tensor([101, 202, 303]),)
    dn = make_denoising(boxes, (torch.tensor([0, 1, 2]),), config, torch.Generator().manual_seed(0), ids)
    assert dn is not None
    positive = dn.positive[0]
    # Each positive carries the key of the box it copies; negatives and padding follow no track.
    for q in torch.nonzero(positive)[:, 0].tolist():
        source = int((boxes[0] - dn.box_targets[0, q]).abs().sum(dim=-1).argmin())
        assert int(dn.track_ids[0, q]) == int(ids[0][source])
    assert dn.track_ids[0, ~positive].eq(UNTRACKED).all()
    assert dn.frame_track_ids[0].tolist() == [101, 202, 303]
    assert dn.frame_labels[0].tolist() == [0, 1, 2]
    carry = dn.carry_groups.tolist()
    assert len(carry) == 2 and len(set(carry)) == 2 and all(0 <= g < 4 for g in carry)
    # Without track keys nothing can be re-targeted, so nothing is carried.
    untracked = make_denoising(boxes, (torch.tensor([0, 1, 2]),), config, torch.Generator().manual_seed(0))
    assert untracked is not None and untracked.carry_groups.numel() == 0
    # More carried groups than groups: all of them are carried.
    every = make_denoising(
        boxes, (torch.tensor([0, 1, 2]),), dataclasses.replace(config, num_temp_dn_groups=9), None, ids
    )
    assert every is not None and every.carry_groups.tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="num_temp_dn_groups"):
        DetectionHeadConfig(num_temp_dn_groups=-1)


def carried_group(
    anchors_xy: list[tuple[float, float]], labels: list[int], ids: list[int]
) -> DenoisingMemory:
    """One carried group for a batch of two rows, slots at these centres."""
    slots = len(labels)
    anchors = torch.zeros(2, 1, slots, VZ + 1)
    anchors[..., :10] = boxes_at(anchors_xy)
    return DenoisingMemory(
        features=torch.arange(2 * slots * E, dtype=torch.float32).view(2, 1, slots, E) + 100.0,
        anchors=anchors,
        labels=torch.tensor(labels).expand(2, 1, slots).clone(),
        track_ids=torch.tensor(ids).expand(2, 1, slots).clone(),
        padding=torch.zeros(2, 1, slots, dtype=torch.bool),
    )


def test_carried_groups_are_retargeted_by_track() -> None:
    config = DetectionHeadConfig(num_dn_groups=2, max_dn_gt=4, num_temp_dn_groups=1)
    # This frame: track 11 moved to (10, 0), track 33 at (-20, 20), track 44 at (30, -30); track 22 is gone.
    now = boxes_at([(10.0, 0.0), (-20.0, 20.0), (30.0, -30.0)])
    labels, ids = torch.tensor([0, 3, 5]), torch.tensor([11, 33, 44])
    dn = make_denoising((now, now), (labels, labels), config, torch.Generator().manual_seed(0), (ids, ids))
    assert dn is not None and dn.num_queries == 2 * 6  # 3 boxes: 6 slots per group
    carried = carried_group(
        [(9.0, 0.5), (0.0, -20.0), (-20.5, 20.3), (40.0, 40.0)],
        labels=[0, 1, BACKGROUND, BACKGROUND],
        ids=[11, 22, UNTRACKED, UNTRACKED],
    )
    features = torch.zeros(2, dn.num_queries, E)
    queries, x, a = carry_denoising(
        dn, carried, carried.anchors, torch.tensor([True, False]), features, dn.anchors, SCALE
    )
    first = slice(0, 6)
    # Row 0 continues: the first group is the carried one, re-targeted.
    assert queries.labels[0, first].tolist() == [0, BACKGROUND, IGNORE, BACKGROUND, IGNORE, IGNORE]
    #   track 11 regresses to its new box; track 22 is gone and scores background; the carried negative
    #   that now lies on track 33 is ignored; the far one stays background; two slots are padding.
    assert torch.equal(queries.box_targets[0, 0], now[0])
    assert queries.box_targets[0, 1:4].eq(0).all()
    assert queries.track_ids[0, first].tolist() == [11] + [UNTRACKED] * 5
    assert queries.padding[0, first].tolist() == [False] * 4 + [True] * 2
    assert torch.equal(x[0, :4], carried.features[0, 0])
    assert x[0, 4:6].eq(0).all()
    assert torch.equal(a[0, :4], carried.anchors[0, 0])
    assert int(queries.positive[0].sum()) == int(dn.positive[0, 6:].sum()) + 1
    # The second group, and every group of the row that does not continue, stay fresh.
    for name in ("labels", "box_targets", "padding", "track_ids", "anchors"):
        fresh, merged = getattr(dn, name), getattr(queries, name)
        assert torch.equal(merged[0, 6:], fresh[0, 6:]), name
        assert torch.equal(merged[1], fresh[1]), name
    assert x[1].eq(0).all() and torch.equal(a[1], dn.anchors[1])
    assert queries.key_padding(3)[0, 3 + 4 : 3 + 6].all()

    # A frame with one box has 2 slots per group: the carried group is cut to its first two slots.
    one = make_denoising(
        (now[:1], now[:1]), (labels[:1],) * 2, config, torch.Generator().manual_seed(0), (ids[:1],) * 2
    )
    assert one is not None
    cut, x, _ = carry_denoising(
        one, carried, carried.anchors, torch.tensor([True, True]), torch.zeros(2, 4, E), one.anchors, SCALE
    )
    assert cut.labels[:, :2].tolist() == [[0, BACKGROUND]] * 2
    assert torch.equal(x[:, :2], carried.features[:, 0, :2])


def test_the_head_carries_groups_between_frames_and_hides_them_from_the_anchors() -> None:
    torch.manual_seed(0)
    cfg = with_overrides(preset("tiny"), ["detection.num_temp_dn_groups=2"])
    model = PerceptionModel(cfg)
    model.eval()  # no dropout: passes with and without queries must agree
    first = make_batch(cfg, seed=1)
    second = dataclasses.replace(first, timestamps_ns=first.timestamps_ns + 500_000_000)

    def queries(batch: Batch, seed: int) -> DenoisingQueries:
        targets = Targets.from_batch(batch, cfg)
        gen = torch.Generator().manual_seed(seed)
        dn = make_denoising(targets.boxes, targets.box_labels, cfg.detection, gen, targets.box_track_ids)
        assert dn is not None
        return dn

    dn1 = queries(first, 0)
    out1 = model(ModelInputs.from_batch(first), dn=dn1)
    memory = out1.memory
    assert memory.dn is not None
    slots = dn1.num_queries // dn1.num_groups
    assert memory.dn.features.shape == (2, 2, slots, cfg.detection.decoder.embed_dims)
    groups = dn1.labels.view(2, dn1.num_groups, slots)[:, dn1.carry_groups]
    assert torch.equal(memory.dn.labels, groups)
    assert out1.detection.dn_carried is None  # a stream's first frame has nothing to take in

    dn2 = queries(second, 1)
    inputs = ModelInputs.from_batch(second, continues=torch.tensor([True, False]))
    out2 = model(inputs, memory, dn=dn2)
    merged = out2.detection.dn_carried
    assert merged is not None and out2.detection.dn_of_layer(0) is dn2
    assert out2.detection.dn_of_layer(1) is merged
    # Row 0 continues: its first two groups are the carried ones. The boxes did not move and keep their
    # tracks, so every carried positive is a positive of the same class, regressing to its box now.
    carried_labels = merged.labels.view(2, dn2.num_groups, -1)[0, :2]
    assert torch.equal(carried_labels[carried_labels >= 0], memory.dn.labels[0][memory.dn.labels[0] >= 0])
    # Row 1 starts a stream: all its groups stay fresh.
    assert torch.equal(merged.labels[1], dn2.labels[1])
    # The anchors cannot see any denoising query: their outputs match a pass without them.
    plain = model(inputs, memory)
    conf = [o.detection.final.cls_logits.sigmoid().amax(-1).sort(dim=1).values for o in (plain, out2)]
    assert torch.allclose(conf[0], conf[1], atol=1e-4)
    # The carried features, not only the carried boxes, enter the later layers of those groups.
    blank = dataclasses.replace(memory.dn, features=torch.zeros_like(memory.dn.features))
    no_features = model(inputs, dataclasses.replace(memory, dn=blank), dn=dn2)
    layer = out2.detection.denoising[1].boxes.view(2, dn2.num_groups, slots, -1)
    other = no_features.detection.denoising[1].boxes.view(2, dn2.num_groups, slots, -1)
    assert not torch.allclose(layer[0, :2], other[0, :2])
    assert torch.allclose(layer[0, 2:], other[0, 2:], atol=1e-5)
    assert torch.allclose(layer[1], other[1], atol=1e-5)
    # A carried slot that was padding is hidden from its group: what it holds changes no other query.
    pad = memory.dn.padding.clone()
    pad[0, 0, -1] = True
    padded = dataclasses.replace(memory.dn, padding=pad)
    noisy = memory.dn.features.clone()
    noisy[0, 0, -1] += 5.0
    outs = [
        model(inputs, dataclasses.replace(memory, dn=dataclasses.replace(padded, features=f)), dn=dn2)
        for f in (memory.dn.features, noisy)
    ]
    group = [o.detection.denoising[-1].boxes.view(2, dn2.num_groups, slots, -1)[0, 0, :-1] for o in outs]
    assert torch.allclose(group[0], group[1], atol=1e-5)
    parts = denoising_loss(out2.detection, cfg.detection)
    total = parts["det_dn_cls"] + parts["det_dn_box"]
    assert torch.isfinite(total)
    total.backward()
    assert model.detection.refine[1].reg[-1].weight.grad is not None


def test_later_layers_are_scored_against_the_carried_targets() -> None:
    """Predictions perfect for the fresh targets cost nothing at layer 0 and something after it."""
    config = DetectionHeadConfig(num_dn_groups=1, max_dn_gt=2, num_classes=3)
    dn = make_denoising((boxes_at([(0.0, 0.0), (20.0, 0.0)]),), (torch.tensor([0, 2]),), config)
    assert dn is not None
    boxes = torch.zeros(1, dn.num_queries, VZ + 1)
    boxes[..., :10] = dn.box_targets
    logits = torch.full((1, dn.num_queries, 3), -20.0)
    logits[0, dn.positive[0], dn.labels[0, dn.positive[0]]] = 20.0
    perfect = DetectionLayerOutput(logits, boxes, torch.zeros(1, dn.num_queries, 2))
    normal = DetectionLayerOutput(torch.zeros(1, 4, 3), torch.zeros(1, 4, VZ + 1), torch.zeros(1, 4, 2))
    # After the first layer, the first positive's target moved 1 m along x.
    moved = dn.box_targets.clone()
    q = int(torch.nonzero(dn.positive[0])[0])
    moved[0, q, X] += 1.0
    later = dataclasses.replace(dn, box_targets=moved)
    one_layer = denoising_loss(DetectionOutput((normal,), (perfect,), dn, later), config)
    assert float(one_layer["det_dn_box"]) == pytest.approx(0.0, abs=1e-6)
    two = denoising_loss(DetectionOutput((normal, normal), (perfect, perfect), dn, later), config)
    expected = config.box_weight * 2.0 * 1.0 / 2  # x weight 2, 1 m, over 2 positives
    assert float(two["det_dn_box"]) == pytest.approx(expected, rel=1e-5)
    # The same outputs without carried targets cost nothing at either layer.
    plain = denoising_loss(DetectionOutput((normal, normal), (perfect, perfect), dn), config)
    assert float(plain["det_dn_box"]) == pytest.approx(0.0, abs=1e-6)
