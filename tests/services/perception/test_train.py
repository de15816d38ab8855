"""Training: overfitting one batch, checkpoint/resume, temporal sampling, grid masking, the prior provider."""

from __future__ import annotations

import csv
import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from priormap.data.samples import Boxes3D
from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap_perception.model.config_io import with_overrides
from priormap_perception.model.heads.detection import DetectionOutput, InstanceMemory
from priormap_perception.model.model import PerceptionModel
from priormap_perception.model.presets import preset
from priormap_perception.train.gridmask import grid_mask_batch
from priormap_perception.train.loop import TrainConfig, Trainer, lr_factor
from priormap_perception.train.run import TrainRun
from priormap_perception.train.sampler import StreamBatchSampler, box_kinds, repeat_factors

from .fixtures import make_batch


@pytest.mark.timeout(900)  # minutes of CPU training; the suite's default 300 s is tight on a loaded machine
def test_overfits_one_batch(tmp_path: Path) -> None:
    """The tiny model on one fixed batch: the total loss falls by more than half in 40 steps."""
    torch.manual_seed(0)
    model = PerceptionModel(preset("tiny"))
    config = TrainConfig(
        lr=2e-3, warmup_steps=5, total_steps=40, grad_clip=10.0, grid_mask=False, log_every=1
    )
    trainer = Trainer(model, config, out_dir=tmp_path)
    batch = make_batch(model.config, seed=0)
    trainer.fit(lambda epoch: [batch] * 40, progress=False)
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    losses = [float(r["loss"]) for r in rows]
    assert len(losses) == 40
    first, last = np.mean(losses[:3]), np.mean(losses[-3:])
    assert last < 0.5 * first, (first, last)
    assert float(rows[-1]["map_line"]) < float(rows[0]["map_line"])
    assert float(rows[-1]["det_box"]) < float(rows[0]["det_box"])
    assert (tmp_path / "last.pt").is_file()


def test_resume_restores_step_optimizer_and_weights(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = preset("tiny:no-prior")
    config = TrainConfig(lr=1e-3, warmup_steps=2, total_steps=3, grid_mask=True)
    trainer = Trainer(PerceptionModel(cfg), config, out_dir=tmp_path)
    batch = make_batch(cfg, prior=False)
    trainer.fit(lambda epoch: [batch, batch], progress=False)
    assert trainer.state.step == 3 and trainer.state.epoch == 2
    resumed = Trainer(PerceptionModel(cfg), dataclasses.replace(config, total_steps=4), out_dir=tmp_path)
    state = resumed.resume(tmp_path / "last.pt")
    assert state.step == 3
    for a, b in zip(trainer.core.parameters(), resumed.core.parameters(), strict=True):
        assert torch.equal(a, b)
    assert resumed.scheduler.last_epoch == 3
    assert resumed.optimizer.state_dict()["state"].keys() == trainer.optimizer.state_dict()["state"].keys()
    resumed.fit(lambda epoch: [batch], progress=False)
    assert resumed.state.step == 4


def test_sequential_steps_carry_denoising_groups_within_a_stream() -> None:
    """With temporal denoising on, each step after a stream's first takes in the previous step's groups."""
    torch.manual_seed(0)
    cfg = with_overrides(preset("tiny:no-prior"), ["detection.num_temp_dn_groups=2"])
    model = PerceptionModel(cfg)
    trainer = Trainer(model, TrainConfig(lr=1e-3, warmup_steps=1, total_steps=5, grid_mask=False))
    carried: list[bool] = []
    kept: list[int] = []

    def record(_module: object, _inputs: object, out: tuple[DetectionOutput, InstanceMemory]) -> None:
        carried.append(out[0].dn_carried is not None)
        kept.append(0 if out[1].dn is None else out[1].dn.num_groups)

    model.detection.register_forward_hook(record)
    stream = [make_batch(cfg, prior=False, t0_ns=10**18 + k * 500_000_000) for k in range(3)]
    trainer.fit(lambda epoch: stream, progress=False)  # 3 steps, then a new epoch restarts the streams
    assert carried == [False, True, True, False, True]
    assert kept == [2] * 5


def test_schedule_warms_up_then_decays() -> None:
    config = TrainConfig(warmup_steps=10, total_steps=110)
    assert lr_factor(0, config) < lr_factor(5, config) < lr_factor(10, config) == 1.0
    assert lr_factor(60, config) < 0.6 and abs(lr_factor(110, config) - config.min_lr_ratio) < 1e-9


def test_stream_sampler_keeps_logs_in_time_order_per_slot() -> None:
    keys = [SampleKey("train", f"log{log}", 1000 * t + log) for log in range(4) for t in (3, 1, 2)]
    sampler = StreamBatchSampler(keys, batch_size=2, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 6
    for slot in range(2):
        seq = [keys[b[slot]] for b in batches]
        for a, b in itertools.pairwise(seq):
            assert a.log_id != b.log_id or a.timestamp_ns < b.timestamp_ns
    ranks = [set(i for b in StreamBatchSampler(keys, 1, rank=r, world_size=2) for i in b) for r in (0, 1)]
    assert not ranks[0] & ranks[1]


def test_stream_sampler_deals_shuffled_pieces_of_logs_when_asked() -> None:
    keys = [SampleKey("train", f"log{log}", 1000 * t + log) for log in range(3) for t in range(9)]
    whole = [keys[b[0]] for b in StreamBatchSampler(keys, batch_size=1, seed=2)]
    sampler = StreamBatchSampler(keys, batch_size=1, seed=2, segment=3)
    pieces = [keys[b[0]] for b in sampler]
    assert set(pieces) == set(whole) == set(keys) and len(pieces) == len(keys)  # each sample once an epoch
    for i in range(0, len(pieces), 3):  # a piece: three consecutive samples of one log, in time order
        piece = pieces[i : i + 3]
        assert len({k.log_id for k in piece}) == 1
        times = [k.timestamp_ns for k in piece]
        assert times == sorted(times) and len(times) == 3
        assert (times[-1] - times[0]) // 1000 == 2
    changes = lambda seq: sum(a.log_id != b.log_id for a, b in itertools.pairwise(seq))  # noqa: E731
    assert changes(whole) == 2 and changes(pieces) > 2  # whole logs one after another; pieces shuffled
    sampler.set_epoch(1)
    assert [keys[b[0]] for b in sampler] != pieces
    with pytest.raises(InvalidArgument, match="segment"):
        StreamBatchSampler(keys, batch_size=1, segment=-1)


def test_repeat_factors_follow_the_share_of_pieces_that_hold_a_kind() -> None:
    units = [frozenset({"car"}), frozenset({"car", "bus"}), frozenset({"car"}), frozenset()]
    car = (4 / 3) ** 0.5  # car in 3 of the 4 pieces
    assert repeat_factors(units, 1.0) == pytest.approx([car, 2.0, car, 1.0])
    assert repeat_factors(units, 0.25) == [1.0, 1.0, 1.0, 1.0]  # bus in 1/4 of them: at the threshold
    with pytest.raises(InvalidArgument, match="repeat_threshold"):
        repeat_factors(units, -0.1)


def test_box_kinds_count_the_trained_boxes_moving_apart_from_standing() -> None:
    boxes = Boxes3D(
        np.array([[10.0, 0, 0], [20.0, 5, 0], [5.0, 1, 0], [60.0, 0, 0], [3.0, 0, 0]]),
        np.ones((5, 3)),
        np.zeros(5),
        np.array([[8.0, 0, 0], [0.1, 0.1, 0], [0, 0, 0], [9.0, 0, 0], [5.0, 0, 0]]),
        np.array([True, True, True, True, False]),
        ("REGULAR_VEHICLE", "REGULAR_VEHICLE", "PEDESTRIAN", "BUS", "BICYCLIST"),
        tuple("abcde"),
        np.array([4, 2, 0, 9, 3]),
    )
    # a box without points and one beyond the range draw no target; a track without velocity stands
    assert box_kinds(boxes, min_points=1, range_m=50.0) == {
        "REGULAR_VEHICLE:moving",
        "REGULAR_VEHICLE",
        "BICYCLIST",
    }
    assert "PEDESTRIAN" in box_kinds(boxes, min_points=0, range_m=50.0)
    assert box_kinds(None, min_points=1, range_m=50.0) == frozenset()


def test_stream_sampler_repeats_the_pieces_of_rare_kinds() -> None:
    keys = [SampleKey("train", f"log{log}", 1000 * t + log) for log in range(4) for t in range(6)]
    kinds = [
        frozenset({"BUS:moving"}) if k.log_id == "log0" and k.timestamp_ns < 2000 else frozenset()
        for k in keys
    ]
    plain = StreamBatchSampler(keys, batch_size=1, seed=3, segment=2)
    off = StreamBatchSampler(keys, batch_size=1, seed=3, segment=2, kinds=kinds, repeat_threshold=0.0)
    assert list(off) == list(plain)  # no threshold: the order without repeats
    sampler = StreamBatchSampler(keys, batch_size=1, seed=3, segment=2, kinds=kinds, repeat_threshold=0.5)
    rare = {i for i, k in enumerate(kinds) if k}
    seen = []
    for epoch in range(40):
        sampler.set_epoch(epoch)
        batches = [b[0] for b in sampler]
        assert set(batches) == set(range(len(keys)))  # every sample still comes each epoch
        seen.append(sum(i in rare for i in batches) / len(rare))
    # the bus piece is 1 of 12: sqrt(0.5 * 12) = 2.45 copies an epoch on average, the others once
    assert set(seen) <= {2.0, 3.0} and 2.3 < float(np.mean(seen)) < 2.6
    with pytest.raises(InvalidArgument, match="kinds"):
        StreamBatchSampler(keys, batch_size=1, segment=2, kinds=kinds[:-1], repeat_threshold=0.5)
    for bad in (-1.0, float("nan")):
        with pytest.raises(InvalidArgument, match="repeat_threshold"):
            StreamBatchSampler(keys, batch_size=1, segment=2, kinds=kinds, repeat_threshold=bad)
    with pytest.raises(InvalidArgument, match="finite"):
        TrainRun(data=Path("d"), out=Path("o"), repeat_threshold=float("inf"))


def test_grid_mask_removes_image_squares_and_point_stripes() -> None:
    cfg = preset("tiny")
    batch = make_batch(cfg)
    always = dataclasses.replace(cfg.grid_mask, prob=1.0)
    masked = grid_mask_batch(batch, always, np.random.default_rng(0), np.random.default_rng(1))
    zeroed = (masked.images == 0).float().mean()
    assert 0.1 < float(zeroed) < 0.5
    assert masked.prior_mask is not None and batch.prior_mask is not None
    assert 0 < int(masked.prior_mask.sum()) < int(batch.prior_mask.sum())
    never = dataclasses.replace(cfg.grid_mask, prob=0.0)
    same = grid_mask_batch(batch, never, np.random.default_rng(0), np.random.default_rng(1))
    assert torch.equal(same.images, batch.images)


def test_grid_mask_blacks_out_the_same_images_with_and_without_a_prior() -> None:
    """Paired rows of an ablation: the prior's masks draw from their own stream, not the images'."""
    cfg = preset("tiny")
    batch = make_batch(cfg)
    bare = dataclasses.replace(batch, prior_points=None, prior_mask=None)
    settings = dataclasses.replace(cfg.grid_mask, prior_drop_prob=0.3)
    with_prior = np.random.default_rng(0), np.random.default_rng(1)
    without = np.random.default_rng(0), np.random.default_rng(1)
    masked_steps = 0
    for _ in range(8):
        a = grid_mask_batch(batch, settings, *with_prior)
        b = grid_mask_batch(bare, settings, *without)
        assert torch.equal(a.images, b.images)
        masked_steps += int(not torch.equal(a.images, batch.images))
    assert 0 < masked_steps < 8  # prob 0.7: both masked and unmasked steps were compared
    # Without a prior its stream is left alone; with one it was drawn from.
    assert without[1].random() == np.random.default_rng(1).random()
    assert with_prior[1].random() != np.random.default_rng(1).random()


def test_prior_dropout_removes_whole_patches_and_draws_nothing_when_off() -> None:
    cfg = preset("tiny")
    batch = make_batch(cfg)
    assert batch.prior_mask is not None and bool(batch.prior_mask.any(dim=1).all())
    everything = dataclasses.replace(cfg.grid_mask, prob=0.0, prior_drop_prob=1.0)
    dropped = grid_mask_batch(batch, everything, np.random.default_rng(0), np.random.default_rng(1))
    assert dropped.prior_mask is not None and not bool(dropped.prior_mask.any())
    assert torch.equal(dropped.images, batch.images)
    half = dataclasses.replace(cfg.grid_mask, prob=0.0, prior_drop_prob=0.5)
    rows = set()
    rng = np.random.default_rng(1)
    for _ in range(20):
        mask = grid_mask_batch(batch, half, np.random.default_rng(0), rng).prior_mask
        assert mask is not None
        for b in range(mask.shape[0]):  # a row is kept whole or dropped whole
            assert torch.equal(mask[b], batch.prior_mask[b]) or not bool(mask[b].any())
            rows.add(bool(mask[b].any()))
    assert rows == {True, False}
    # Off (the default), nothing more is drawn than the point coin: earlier runs replay.
    off, fresh = np.random.default_rng(2), np.random.default_rng(2)
    grid_mask_batch(batch, dataclasses.replace(cfg.grid_mask, prob=0.0), np.random.default_rng(0), off)
    fresh.random()
    assert off.random() == fresh.random()
    with pytest.raises(InvalidArgument):
        dataclasses.replace(cfg.grid_mask, prior_drop_prob=1.5)
    with pytest.raises(InvalidArgument, match="prior_drive_drop_prob"):
        dataclasses.replace(cfg.grid_mask, prior_drive_drop_prob=-0.1)


def test_service_prior_provider_excludes_the_own_log(tmp_path: Path) -> None:
    from priormap.mapformat import TileKey
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_traversal
    from priormap_perception.prior import PatchOptions, ServicePriorProvider

    service = MapTileService(MapStore(str(tmp_path / "store"), descriptor_dim=8), cache_bytes=1 << 24)
    tiles = [TileKey("PIT", tx, ty) for tx in (-1, 0) for ty in (-1, 0)]
    metas = []
    for i in range(2):
        meta, layers = synthetic_traversal(i, city="PIT", tiles=tiles, points_per_tile=200, descriptor_dim=8)
        session = service.begin_traversal(meta)
        ids = [service.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
        service.commit_traversal(session, ids)
        metas.append(meta)

    class FakeSample:
        log_id = metas[0].log_id
        city_name = "PIT"
        city_T_ego = SE3(np.eye(3), np.array([10.0, 0.0, 0.0]))
        timestamp_ns = metas[0].start_time_ns + 10**9

    provider = ServicePriorProvider(service, descriptor_dim=4)
    points = provider(FakeSample())  # type: ignore[arg-type]

    def xs(index: int) -> np.ndarray:
        layers = synthetic_traversal(index, city="PIT", tiles=tiles, points_per_tile=200, descriptor_dim=8)[1]
        return np.sort(np.concatenate([p.xyz_city[:, 0] for p in layers.values()]) - 10.0)

    assert points.shape[1] == 7 + 4
    np.testing.assert_allclose(np.sort(points[:, 0]), xs(1), atol=1e-3)  # only the other log's traversal
    assert not np.allclose(xs(0), xs(1), atol=1e-3)
    assert float(points[:, 0].min()) < -50 and float(points[:, 3].min()) >= 0.5  # ego frame, confidences
    assert float(points[:, 4:7].min()) >= 0.0 and float(points[:, 4:7].max()) <= 1.0
    same, drive = provider.by_drive(FakeSample())  # type: ignore[arg-type]
    np.testing.assert_array_equal(same, points)
    assert drive.tolist() == [0] * len(points)  # one other drive
    # merged into 2 m voxels as the perception service can ask: one point per occupied voxel
    merged = ServicePriorProvider(service, 4, options=PatchOptions(merge_voxel_m=2.0))(FakeSample())  # type: ignore[arg-type]
    cells = np.unique(np.floor((points[:, :3] + np.array([10.0, 0.0, 0.0], np.float32)) / 2.0), axis=0)
    assert merged.shape == (len(cells), 7 + 4) and len(merged) < len(points)
    for bad in (-1.0, 0.001, 11.0):
        with pytest.raises(InvalidArgument, match="merge_voxel_m"):
            PatchOptions(merge_voxel_m=bad)
    service.close()


def test_service_prior_provider_numbers_the_drives_of_a_patch(tmp_path: Path) -> None:
    from priormap.mapformat import TileKey
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_traversal
    from priormap_perception.prior import ServicePriorProvider

    service = MapTileService(MapStore(str(tmp_path / "store"), descriptor_dim=8), cache_bytes=1 << 24)
    tiles = [TileKey("PIT", tx, ty) for tx in (-1, 0) for ty in (-1, 0)]
    xs = {}
    for i in range(3):
        meta, layers = synthetic_traversal(
            i, city="PIT", tiles=tiles, points_per_tile=100 + 50 * i, descriptor_dim=8
        )
        session = service.begin_traversal(meta)
        ids = [service.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
        service.commit_traversal(session, ids)
        xs[meta.log_id] = np.sort(np.concatenate([p.xyz_city[:, 0] for p in layers.values()]))

    class FakeSample:
        log_id = "a-log-in-no-store"
        city_name = "PIT"
        city_T_ego = SE3(np.eye(3), np.array([0.0, 0.0, 0.0]))
        timestamp_ns = 0

    points, drive = ServicePriorProvider(service, descriptor_dim=0).by_drive(FakeSample())  # type: ignore[arg-type]
    assert sorted(set(drive.tolist())) == [0, 1, 2] and drive.shape == (len(points),)
    # each number is one whole drive: its points are exactly one traversal's
    by_number = [np.sort(points[drive == d, 0]) for d in range(3)]
    for x in xs.values():
        assert sum(len(b) == len(x) and np.allclose(b, x, atol=1e-3) for b in by_number) == 1
    service.close()
