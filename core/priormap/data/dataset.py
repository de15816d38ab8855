"""Torch `Dataset` over AV2-layout samples and the `collate` that pads a batch into tensors.

Notation:
    B: batch size.
    C: number of cameras (7).
    H, W: final image size.
    M: most boxes in a sample of the batch; P: most polylines; K: points per polyline.
    N: most prior points; F: prior feature channels after xyz.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from av2.evaluation import SensorCompetitionCategories

from priormap.data.augment import (
    BevAugConfig,
    ImageAugConfig,
    augment_sample_bev,
    augment_sample_images,
    draw_image_aug,
)
from priormap.data.av2_reader import AV2Reader
from priormap.data.samples import Boxes3D, Sample
from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF32, NDArrayI64

DETECTION_CLASSES: tuple[str, ...] = tuple(str(c.value) for c in SensorCompetitionCategories)
"""The 26 AV2 evaluation categories; a box label indexes this tuple."""

UNTRACKED = -1
"""`Batch.box_track_ids` of padding (no track)."""


def track_key(track_uuid: str) -> int:
    """A stable non-negative int64 key of a track uuid (the first 63 bits of its BLAKE2b digest).

    Tensors cannot hold strings; training matches boxes of consecutive frames by this key.
    """
    digest = hashlib.blake2b(track_uuid.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFF_FFFF_FFFF_FFFF


PriorProvider = Callable[[Sample], NDArrayF32]
"""Returns the (N, 3+F) prior points of a sample, xyz in its (unaugmented) ego frame."""


@runtime_checkable
class DrivePriorProvider(Protocol):
    """A `PriorProvider` that also says which earlier drive each point came from."""

    def __call__(self, sample: Sample) -> NDArrayF32:
        """The (N, 3+F) prior points of the sample, as a `PriorProvider`."""
        ...

    def by_drive(self, sample: Sample) -> tuple[NDArrayF32, NDArrayI64]:
        """The (N, 3+F) points and (N,) drive numbers 0.. of the sample's prior."""
        ...


@dataclass(frozen=True)
class DatasetConfig:
    """How samples are augmented.

    Attributes:
        image: resize/crop of every camera to one size (random parts only when `train`).
        bev: random BEV augmentation, or None for none (applied only when `train`).
        train: draw random augmentations.
        seed: base of the per-item random streams (item i in epoch e uses seed (seed, e, i)).
        bev_per_log: draw the BEV augmentation once per log and epoch, so that every frame of a sequence
            shares it (as SparseDrive keeps one augmentation per sequence: the instance bank carries
            features from frame to frame), instead of once per item.
        prior_drive_drop_prob: in training, each earlier drive of a sample's prior is left out with this
            probability (one is always kept), drawn anew every epoch; needs a `DrivePriorProvider`.
        prior_box_m: ((x_min, x_max), (y_min, y_max), (z_min, z_max)) of the model's frame: prior points
            outside it after augmentation are dropped (the model's voxel grid would drop them anyway; a
            training patch is fetched wider than the grid so that a rotation leaves no corner empty, and
            carrying the rest costs time and memory). None: keep every point.
        min_box_points: keep only boxes with at least this many LiDAR points inside (0: every box; a
            box whose count is unknown is kept). av2's evaluator scores only boxes with a point inside;
            trained on the others too, the model learns to place boxes where the scores count them false.
    """

    image: ImageAugConfig = field(default_factory=ImageAugConfig)
    bev: BevAugConfig | None = None
    train: bool = False
    seed: int = 0
    bev_per_log: bool = True
    prior_drive_drop_prob: float = 0.0
    prior_box_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    min_box_points: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.prior_drive_drop_prob <= 1.0:
            raise InvalidArgument(
                "prior_drive_drop_prob", f"must be in [0, 1], got {self.prior_drive_drop_prob}"
            )
        if self.min_box_points < 0:
            raise InvalidArgument("min_box_points", f"must be >= 0, got {self.min_box_points}")


class AV2Dataset(torch.utils.data.Dataset[Sample]):
    """Samples of one or more AV2-layout splits, augmented consistently, as `Sample`s."""

    def __init__(
        self,
        readers: Sequence[AV2Reader],
        keys: Sequence[SampleKey],
        config: DatasetConfig | None = None,
        prior_provider: PriorProvider | None = None,
    ) -> None:
        """Build a dataset.

        Args:
            readers: one reader per split the keys refer to.
            keys: the samples (e.g. from `splits.build_index`).
            config: augmentation settings.
            prior_provider: source of prior-map points per sample, or None for none.

        Raises:
            NotFound: a key names a split without a reader.
            InvalidArgument: drives are to be dropped from a prior that does not say which is which.
        """
        self.config = config or DatasetConfig()
        if self.config.prior_drive_drop_prob > 0 and not isinstance(prior_provider, DrivePriorProvider):
            raise InvalidArgument(
                "prior_provider", "dropping prior drives needs a provider with by_drive (and a prior)"
            )
        self._readers = {r.split: r for r in readers}
        for key in keys:
            if key.split not in self._readers:
                raise NotFound("keys", f"no reader for split {key.split!r}")
        self.keys = list(keys)
        self.prior_provider = prior_provider
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the random stream of every item (call once per epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> Sample:
        key = self.keys[index]
        sample = self._readers[key.split].read_sample(key.log_id, key.timestamp_ns)
        least = self.config.min_box_points
        if least and sample.boxes is not None:
            sample = dataclasses.replace(sample, boxes=visible_boxes(sample.boxes, least))
        if self.prior_provider is not None:
            sample = _with_prior(sample, self._prior(sample, index))
        rng = np.random.default_rng([self.config.seed, self.epoch, index]) if self.config.train else None
        augs = tuple(draw_image_aug(c.intrinsics, self.config.image, rng) for c in sample.cameras)
        sample = augment_sample_images(sample, augs)
        if rng is not None and self.config.bev is not None:
            sample = augment_sample_bev(sample, self.config.bev.draw(self._bev_rng(key, index)))
        if self.config.prior_box_m is not None and sample.prior_points is not None:
            sample = _with_prior(sample, _inside(sample.prior_points, self.config.prior_box_m))
        return sample

    def _bev_rng(self, key: SampleKey, index: int) -> np.random.Generator:
        """The stream of an item's BEV augmentation: the log's (per epoch) or the item's own."""
        if not self.config.bev_per_log:
            return np.random.default_rng([self.config.seed, self.epoch, index, 2])
        log = int.from_bytes(hashlib.blake2b(key.log_id.encode(), digest_size=8).digest(), "little")
        return np.random.default_rng([self.config.seed, self.epoch, log, 2])

    def _prior(self, sample: Sample, index: int) -> NDArrayF32:
        """The sample's prior points; in training, without the drives that this epoch leaves out."""
        assert self.prior_provider is not None
        drop = self.config.prior_drive_drop_prob
        if not (self.config.train and drop > 0 and isinstance(self.prior_provider, DrivePriorProvider)):
            return self.prior_provider(sample)
        points, drive = self.prior_provider.by_drive(sample)
        if points.shape[0] == 0:
            return points
        num_drives = int(drive.max()) + 1
        # a stream of its own, so the image and BEV draws stay those of a run without drive dropout
        rng = np.random.default_rng([self.config.seed, self.epoch, index, 1])
        keep = rng.random(num_drives) >= drop  # (num_drives,)
        if not keep.any():
            keep[rng.integers(num_drives)] = True
        kept: NDArrayF32 = points[keep[drive]]
        return kept


def visible_boxes(boxes: Boxes3D, min_points: int) -> Boxes3D:
    """The boxes with at least `min_points` LiDAR points inside, and those whose count is unknown (< 0)."""
    counts = boxes.num_interior_pts
    return boxes.take((counts >= min_points) | (counts < 0))


def _inside(points: NDArrayF32, box_m: tuple[tuple[float, float], ...]) -> NDArrayF32:
    """The points whose x, y and z lie in the half-open ranges of `box_m`."""
    keep = np.ones(points.shape[0], dtype=bool)
    for axis, (lo, hi) in enumerate(box_m):
        keep &= (points[:, axis] >= lo) & (points[:, axis] < hi)
    kept: NDArrayF32 = points[keep]
    return kept


def _with_prior(sample: Sample, points: NDArrayF32) -> Sample:
    return dataclasses.replace(sample, prior_points=points)


@dataclass(frozen=True, eq=False)
class Batch:
    """A padded batch of samples as tensors (masks are True on real entries).

    Attributes:
        images: (B, C, 3, H, W) uint8 RGB.
        intrinsics: (B, C, 3, 3) float32 camera matrices of the final images.
        ego_T_cam: (B, C, 4, 4) float32 camera-to-label transforms (`Sample.aug_T_cam`: the rigid
            calibration with the BEV augmentation folded in).
        aug_T_ego: (B, 4, 4) float32 BEV augmentation (identity when none).
        city_T_ego: (B, 4, 4) float64 ego poses (physical, unaugmented).
        timestamps_ns: (B,) int64 sweep times.
        log_ids: B log ids.
        depth: (B, C, H, W) float32 sparse LiDAR depth, 0 where none.
        box_center_m: (B, M, 3) float32.
        box_size_lwh_m: (B, M, 3) float32.
        box_yaw_rad: (B, M) float32.
        box_velocity_mps: (B, M, 3) float32.
        box_labels: (B, M) int64 index into `DETECTION_CLASSES`, -1 on padding.
        box_mask: (B, M) bool; False on padding and on categories outside the 26 evaluated ones.
        box_track_ids: (B, M) int64 `track_key` of each box's track, `UNTRACKED` on padding.
        polylines_m: (B, P, K, 2) float32.
        polyline_labels: (B, P) int64 index into `MAP_CLASSES`, -1 on padding.
        polyline_mask: (B, P) bool.
        prior_points: (B, N, 3+F) float32, or None when the samples carry no prior.
        prior_mask: (B, N) bool, or None.
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    ego_T_cam: torch.Tensor
    aug_T_ego: torch.Tensor
    city_T_ego: torch.Tensor
    timestamps_ns: torch.Tensor
    log_ids: tuple[str, ...]
    depth: torch.Tensor
    box_center_m: torch.Tensor
    box_size_lwh_m: torch.Tensor
    box_yaw_rad: torch.Tensor
    box_velocity_mps: torch.Tensor
    box_labels: torch.Tensor
    box_mask: torch.Tensor
    box_track_ids: torch.Tensor
    polylines_m: torch.Tensor
    polyline_labels: torch.Tensor
    polyline_mask: torch.Tensor
    prior_points: torch.Tensor | None
    prior_mask: torch.Tensor | None


def collate(samples: Sequence[Sample]) -> Batch:
    """Stack and pad samples into a `Batch` (images must share one size: use the dataset's image aug).

    Raises:
        InvalidArgument: the batch is empty, a sample lacks images, images differ in size, or only some
            samples carry prior points.
    """
    if not samples:
        raise InvalidArgument("samples", "empty batch")
    images = []
    for sample in samples:
        for cam in sample.cameras:
            if cam.image is None:
                raise InvalidArgument(f"{sample.log_id}/{sample.timestamp_ns}", f"{cam.name} has no image")
        images.append(np.stack([c.image for c in sample.cameras if c.image is not None]))
    shapes = {i.shape for i in images}
    if len(shapes) != 1:
        raise InvalidArgument("samples", f"images differ in size: {sorted(shapes)}")
    b = len(samples)
    c, h, w, _ = images[0].shape
    depth = np.zeros((b, c, h, w), dtype=np.float32)
    for i, sample in enumerate(samples):
        for j, cam in enumerate(sample.cameras):
            if cam.depth is not None:
                depth[i, j] = cam.depth.to_dense()

    m = max((len(s.boxes) for s in samples if s.boxes is not None), default=0)
    box_center = np.zeros((b, m, 3), np.float32)
    box_size = np.zeros((b, m, 3), np.float32)
    box_yaw = np.zeros((b, m), np.float32)
    box_velocity = np.zeros((b, m, 3), np.float32)
    box_labels = np.full((b, m), -1, np.int64)
    box_tracks = np.full((b, m), UNTRACKED, np.int64)
    for i, sample in enumerate(samples):
        if sample.boxes is None:
            continue
        n = len(sample.boxes)
        box_center[i, :n] = sample.boxes.center_m
        box_size[i, :n] = sample.boxes.size_lwh_m
        box_yaw[i, :n] = sample.boxes.yaw_rad
        box_velocity[i, :n] = sample.boxes.velocity_mps
        box_labels[i, :n] = [
            DETECTION_CLASSES.index(k) if k in DETECTION_CLASSES else -1 for k in sample.boxes.category
        ]
        box_tracks[i, :n] = [track_key(t) for t in sample.boxes.track_id]

    k = next((s.map_polylines.points_m.shape[1] for s in samples if s.map_polylines is not None), 0)
    p = max((len(s.map_polylines) for s in samples if s.map_polylines is not None), default=0)
    polylines = np.zeros((b, p, k, 2), np.float32)
    polyline_labels = np.full((b, p), -1, np.int64)
    for i, sample in enumerate(samples):
        if sample.map_polylines is not None:
            n = len(sample.map_polylines)
            polylines[i, :n] = sample.map_polylines.points_m
            polyline_labels[i, :n] = sample.map_polylines.labels

    has_prior = [s.prior_points is not None for s in samples]
    prior = prior_mask = None
    if any(has_prior):
        if not all(has_prior):
            raise InvalidArgument("samples", "only some samples carry prior points")
        arrays = [s.prior_points for s in samples if s.prior_points is not None]
        widths = {a.shape[1] for a in arrays}
        if len(widths) != 1:
            raise InvalidArgument("samples", f"prior points differ in width: {sorted(widths)}")
        n_max = max(a.shape[0] for a in arrays)
        prior_np = np.zeros((b, n_max, widths.pop()), np.float32)
        mask_np = np.zeros((b, n_max), bool)
        for i, a in enumerate(arrays):
            prior_np[i, : a.shape[0]] = a
            mask_np[i, : a.shape[0]] = True
        prior, prior_mask = torch.from_numpy(prior_np), torch.from_numpy(mask_np)

    intrinsics = np.stack([np.stack([cam.intrinsics.K for cam in s.cameras]) for s in samples])
    ego_T_cam = np.stack([np.stack([s.aug_T_cam(j) for j in range(c)]) for s in samples])
    return Batch(
        images=torch.from_numpy(np.stack(images)).permute(0, 1, 4, 2, 3).contiguous(),  # (B, C, 3, H, W)
        intrinsics=torch.from_numpy(intrinsics.astype(np.float32)),
        ego_T_cam=torch.from_numpy(ego_T_cam.astype(np.float32)),
        aug_T_ego=torch.from_numpy(np.stack([s.aug_matrix for s in samples]).astype(np.float32)),
        city_T_ego=torch.from_numpy(np.stack([s.city_T_ego.as_matrix() for s in samples])),
        timestamps_ns=torch.tensor([s.timestamp_ns for s in samples], dtype=torch.int64),
        log_ids=tuple(s.log_id for s in samples),
        depth=torch.from_numpy(depth),
        box_center_m=torch.from_numpy(box_center),
        box_size_lwh_m=torch.from_numpy(box_size),
        box_yaw_rad=torch.from_numpy(box_yaw),
        box_velocity_mps=torch.from_numpy(box_velocity),
        box_labels=torch.from_numpy(box_labels),
        box_mask=torch.from_numpy(box_labels >= 0),
        box_track_ids=torch.from_numpy(box_tracks),
        polylines_m=torch.from_numpy(polylines),
        polyline_labels=torch.from_numpy(polyline_labels),
        polyline_mask=torch.from_numpy(polyline_labels >= 0),
        prior_points=prior,
        prior_mask=prior_mask,
    )
