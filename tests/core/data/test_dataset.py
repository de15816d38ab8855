"""Splits, 2 Hz index, torch Dataset and collate on a copy of the real fixture log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from priormap.data.augment import BevAugConfig, ImageAugConfig
from priormap.data.av2_reader import AV2Reader
from priormap.data.dataset import (
    DETECTION_CLASSES,
    UNTRACKED,
    AV2Dataset,
    DatasetConfig,
    collate,
    track_key,
    visible_boxes,
)
from priormap.data.samples import Boxes3D, Sample
from priormap.data.splits import SampleKey, build_index, read_log_list, subsample
from priormap.errors import InvalidArgument, NotFound

from .av2_fixture import LIDAR_TS, LOG_ID, annotated_timestamps, make_log_copy


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_log_copy(tmp_path_factory.mktemp("ds"), extra_sweeps=10)


def test_index_keeps_every_fifth_sweep(root: Path) -> None:
    reader = AV2Reader(root, "train")
    sweeps = reader.lidar_timestamps(LOG_ID)
    assert sweeps == annotated_timestamps()[:11]
    keys = build_index(reader)
    assert [k.timestamp_ns for k in keys] == [sweeps[0], sweeps[5], sweeps[10]]
    # 10 Hz sweeps become 2 Hz samples.
    assert np.allclose(np.diff([k.timestamp_ns for k in keys]) * 1e-9, 0.5, atol=0.01)
    assert build_index(reader, [LOG_ID], interval=1) == [SampleKey("train", LOG_ID, t) for t in sweeps]
    with pytest.raises(NotFound):
        build_index(reader, ["missing-log"])
    with pytest.raises(InvalidArgument):
        subsample([3, 1, 2])


def test_log_list(tmp_path: Path) -> None:
    path = tmp_path / "val.txt"
    path.write_text(f"# val logs\n{LOG_ID}\n\nother-log  # note\n")
    assert read_log_list(path) == (LOG_ID, "other-log")
    path.write_text(f"{LOG_ID}\n{LOG_ID}\n")
    with pytest.raises(InvalidArgument):
        read_log_list(path)
    with pytest.raises(NotFound):
        read_log_list(tmp_path / "none.txt")


def prior_of(sample: Sample) -> np.ndarray:
    n = 10 + int(sample.timestamp_ns % 7)
    points = np.zeros((n, 7), np.float32)
    points[:, 0] = np.arange(n)
    return points


def test_dataset_and_collate_shapes_and_masks(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    config = DatasetConfig(image=ImageAugConfig(64, 48), train=False)
    dataset = AV2Dataset([reader], keys, config, prior_provider=prior_of)
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, collate_fn=collate)
    batch = next(iter(loader))
    assert batch.images.shape == (2, 7, 3, 48, 64) and batch.images.dtype == torch.uint8
    assert batch.intrinsics.shape == (2, 7, 3, 3)
    assert batch.ego_T_cam.shape == (2, 7, 4, 4) and batch.city_T_ego.shape == (2, 4, 4)
    assert batch.depth.shape == (2, 7, 48, 64) and (batch.depth > 0).any()
    assert batch.timestamps_ns.tolist() == [k.timestamp_ns for k in keys[:2]]
    samples = [dataset[0], dataset[1]]
    for i, sample in enumerate(samples):
        assert sample.boxes is not None and sample.map_polylines is not None
        n = len(sample.boxes)
        evaluated = np.array([c in DETECTION_CLASSES for c in sample.boxes.category])
        assert batch.box_mask[i].sum().item() == evaluated.sum()
        assert not batch.box_mask[i, n:].any()
        np.testing.assert_allclose(batch.box_center_m[i, :n].numpy(), sample.boxes.center_m, atol=1e-5)
        np.testing.assert_allclose(
            batch.box_velocity_mps[i, :n].numpy(), sample.boxes.velocity_mps, atol=1e-5
        )
        assert batch.box_track_ids[i, :n].tolist() == [track_key(t) for t in sample.boxes.track_id]
        assert batch.box_track_ids[i, n:].eq(UNTRACKED).all()
        p = len(sample.map_polylines)
        assert batch.polyline_mask[i].sum().item() == p
        np.testing.assert_array_equal(batch.polylines_m[i, :p].numpy(), sample.map_polylines.points_m)
        assert batch.prior_points is not None and batch.prior_mask is not None
        assert batch.prior_mask[i].sum().item() == len(prior_of(sample))
        np.testing.assert_allclose(batch.ego_T_cam[i, 0].numpy(), sample.aug_T_cam(0), atol=1e-6)
        np.testing.assert_array_equal(batch.images[i, 3].permute(1, 2, 0).numpy(), sample.cameras[3].image)
        np.testing.assert_allclose(batch.depth[i, 3].numpy(), sample.cameras[3].depth.to_dense())
    assert batch.polylines_m.shape[2:] == (20, 2)
    assert batch.box_mask.shape[1] == max(len(s.boxes) for s in samples if s.boxes is not None)
    # A track keeps its key from sample to sample, and distinct tracks get distinct keys.
    a, b = (s.boxes for s in samples)
    assert a is not None and b is not None
    shared = set(a.track_id) & set(b.track_id)
    assert shared
    keys_a = dict(zip(a.track_id, batch.box_track_ids[0].tolist(), strict=False))
    keys_b = dict(zip(b.track_id, batch.box_track_ids[1].tolist(), strict=False))
    assert all(keys_a[t] == keys_b[t] for t in shared)
    assert len(set(keys_a.values())) == len(set(a.track_id))
    assert all(0 <= k < 2**63 for k in keys_a.values())
    assert track_key("a") == track_key("a") != track_key("b")


def test_training_keeps_the_boxes_the_evaluator_scores(root: Path) -> None:
    """`min_box_points` drops exactly the boxes av2 leaves out (no LiDAR point inside), keeps the rest."""
    reader = AV2Reader(root, "train")
    keys = build_index(reader)[:2]
    image = ImageAugConfig(64, 48)
    every = AV2Dataset([reader], keys, DatasetConfig(image=image))
    visible = AV2Dataset([reader], keys, DatasetConfig(image=image, min_box_points=1))
    for i in range(len(keys)):
        a, b = every[i].boxes, visible[i].boxes
        assert a is not None and b is not None
        seen = a.num_interior_pts > 0
        assert 0 < seen.sum() < len(a)  # the real log has both kinds in each sample
        assert b.track_id == tuple(t for t, s in zip(a.track_id, seen, strict=True) if s)
        np.testing.assert_array_equal(b.center_m, a.center_m[seen])
        np.testing.assert_array_equal(b.num_interior_pts, a.num_interior_pts[seen])
        assert b.category == tuple(c for c, s in zip(a.category, seen, strict=True) if s)
        batch = collate([visible[i]])
        assert batch.box_mask.sum().item() == sum(c in DETECTION_CLASSES for c in b.category)
    with pytest.raises(InvalidArgument, match="min_box_points"):
        DatasetConfig(min_box_points=-1)


def test_boxes_of_unknown_point_count_are_kept() -> None:
    boxes = Boxes3D(
        np.zeros((3, 3)),
        np.ones((3, 3)),
        np.zeros(3),
        np.zeros((3, 3)),
        np.zeros(3, bool),
        ("PEDESTRIAN",) * 3,
        ("a", "b", "c"),
        np.array([-1, 0, 5]),
    )
    assert visible_boxes(boxes, 1).track_id == ("a", "c")
    assert visible_boxes(boxes, 6).track_id == ("a",)
    with pytest.raises(InvalidArgument, match="keep"):
        boxes.take(np.ones(2, bool))


def test_training_augmentation_is_seeded_and_consistent(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    config = DatasetConfig(
        image=ImageAugConfig(64, 48, scale_range=(1.0, 1.3), crop_jitter=1.0),
        bev=BevAugConfig(),
        train=True,
        seed=7,
    )
    dataset = AV2Dataset([reader], keys, config, prior_provider=prior_of)
    a, b = dataset[0], dataset[0]
    np.testing.assert_array_equal(a.aug_matrix, b.aug_matrix)
    assert not np.allclose(a.aug_matrix, np.eye(4))
    dataset.set_epoch(1)
    c = dataset[0]
    assert not np.allclose(a.aug_matrix, c.aug_matrix)
    plain = AV2Dataset([reader], keys, DatasetConfig(image=ImageAugConfig(64, 48)))[0]
    assert a.boxes is not None and plain.boxes is not None
    linear = a.aug_matrix[:3, :3]
    np.testing.assert_allclose(a.boxes.center_m, plain.boxes.center_m @ linear.T, atol=1e-9)
    assert a.prior_points is not None
    np.testing.assert_allclose(
        a.prior_points[:, :3], prior_of(plain)[:, :3] @ linear.T.astype(np.float32), atol=1e-4
    )
    batch = collate([a, c])
    np.testing.assert_allclose(batch.aug_T_ego[0].numpy(), a.aug_matrix, atol=1e-6)
    np.testing.assert_allclose(batch.city_T_ego[0].numpy(), a.city_T_ego.as_matrix())


def test_every_frame_of_a_log_shares_the_bev_augmentation_of_its_epoch(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    assert len(keys) >= 2 and len({k.log_id for k in keys}) == 1
    config = DatasetConfig(image=ImageAugConfig(64, 48), bev=BevAugConfig(), train=True, seed=3)
    dataset = AV2Dataset([reader], keys, config)
    first = [dataset[i].aug_matrix for i in range(len(keys))]
    assert all(np.array_equal(first[0], m) for m in first[1:])
    dataset.set_epoch(1)
    assert not np.allclose(dataset[0].aug_matrix, first[0])
    per_item = AV2Dataset([reader], keys, DatasetConfig(**{**config.__dict__, "bev_per_log": False}))
    assert not np.allclose(per_item[0].aug_matrix, per_item[1].aug_matrix)


def test_prior_points_outside_the_model_s_box_are_dropped_after_augmentation(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    box = ((-6.0, 6.0), (-5.0, 5.0), (-1.0, 1.0))
    config = DatasetConfig(image=ImageAugConfig(64, 48), bev=BevAugConfig(), train=True, seed=3)
    full = AV2Dataset([reader], keys, config, prior_provider=prior_of)[0]
    cropped = AV2Dataset([reader], keys, DatasetConfig(**{**config.__dict__, "prior_box_m": box}), prior_of)[
        0
    ]
    assert full.prior_points is not None and cropped.prior_points is not None
    inside = np.ones(len(full.prior_points), dtype=bool)
    for axis, (lo, hi) in enumerate(box):
        inside &= (full.prior_points[:, axis] >= lo) & (full.prior_points[:, axis] < hi)
    assert 0 < inside.sum() < len(full.prior_points)
    np.testing.assert_array_equal(cropped.prior_points, full.prior_points[inside])


class ThreeDrives:
    """A prior of three earlier drives, 10, 20 and 30 points, each point's x its drive's number."""

    def __call__(self, sample: Sample) -> np.ndarray:
        return self.by_drive(sample)[0]

    def by_drive(self, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
        drive = np.repeat(np.arange(3), [10, 20, 30])
        points = np.zeros((60, 7), np.float32)
        points[:, 0] = drive
        return points, drive


def test_training_drops_whole_prior_drives_anew_each_epoch(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    image = ImageAugConfig(64, 48)
    config = DatasetConfig(image=image, train=True, seed=3, prior_drive_drop_prob=0.5)
    dataset = AV2Dataset([reader], keys, config, prior_provider=ThreeDrives())
    seen = set()
    for epoch in range(8):
        dataset.set_epoch(epoch)
        for index in range(len(keys)):
            sample = dataset[index]
            assert sample.prior_points is not None
            drives, counts = np.unique(sample.prior_points[:, 0].astype(int), return_counts=True)
            assert len(drives) >= 1  # one drive is always kept
            assert counts.tolist() == [10 * (d + 1) for d in drives]  # a drive is kept whole or not at all
            seen.add(tuple(drives))
            again = dataset[index]  # the same epoch and item draw the same drives
            assert again.prior_points is not None
            np.testing.assert_array_equal(again.prior_points, sample.prior_points)
    assert len(seen) > 3 and (0, 1, 2) in seen
    # Off (0) or in evaluation nothing is dropped; the other draws are those of a run without it.
    plain = DatasetConfig(image=image, train=True, seed=3)
    for other in (plain, DatasetConfig(image=image, train=False, prior_drive_drop_prob=0.5)):
        sample = AV2Dataset([reader], keys, other, prior_provider=ThreeDrives())[0]
        assert sample.prior_points is not None and len(sample.prior_points) == 60
    np.testing.assert_array_equal(
        AV2Dataset([reader], keys, plain, prior_provider=ThreeDrives())[1].aug_matrix, dataset[1].aug_matrix
    )
    always = DatasetConfig(image=image, train=True, prior_drive_drop_prob=1.0)
    sample = AV2Dataset([reader], keys, always, prior_provider=ThreeDrives())[0]
    assert sample.prior_points is not None and len(np.unique(sample.prior_points[:, 0])) == 1
    with pytest.raises(InvalidArgument, match="by_drive"):
        AV2Dataset([reader], keys, config, prior_provider=prior_of)
    with pytest.raises(InvalidArgument, match="prior_drive_drop_prob"):
        DatasetConfig(prior_drive_drop_prob=1.5)


def test_collate_rejects_mixed_input(root: Path) -> None:
    reader = AV2Reader(root, "train")
    keys = build_index(reader)
    with_prior = AV2Dataset(
        [reader], keys, DatasetConfig(image=ImageAugConfig(64, 48)), prior_provider=prior_of
    )
    without = AV2Dataset([reader], keys, DatasetConfig(image=ImageAugConfig(64, 48)))
    with pytest.raises(InvalidArgument, match="prior"):
        collate([with_prior[0], without[1]])
    other_size = AV2Dataset([reader], keys, DatasetConfig(image=ImageAugConfig(32, 32)))
    with pytest.raises(InvalidArgument, match="size"):
        collate([without[0], other_size[0]])
    with pytest.raises(InvalidArgument):
        collate([])
    with pytest.raises(NotFound):
        AV2Dataset([reader], [SampleKey("val", LOG_ID, LIDAR_TS)])
