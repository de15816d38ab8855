"""Augmentations that stay consistent across images, intrinsics, depth, boxes, polylines and prior points.

Two kinds (as in BEVDet/BEVDepth "ida" and "bda"):
- image resize/crop per camera: the image, its intrinsics and its sparse depth move together;
- BEV rotation/scale/flip per sample: boxes (centre, size, yaw, velocity), map polylines and prior
  points move into the augmented frame `aug = aug_T_ego @ ego`, and the same matrix is folded into the
  camera-to-label transform (`Sample.aug_T_cam`), so image-to-BEV geometry stays consistent.

Notation:
    N: number of prior points; F: their feature channels after xyz.
    M: number of boxes. P, K: number of polylines, points per polyline.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

from priormap.data.samples import Boxes3D, CameraFrame, MapPolylines, Sample, SparseDepth
from priormap.errors import InvalidArgument
from priormap.geometry import PinholeIntrinsics
from priormap.typing import NDArrayF32, NDArrayF64


@dataclass(frozen=True)
class ImageAug:
    """Resize one camera image to (resized_width_px, resized_height_px), then crop a window.

    Attributes:
        resized_width_px: width after resizing.
        resized_height_px: height after resizing.
        crop_x_px: left edge of the crop in the resized image.
        crop_y_px: top edge of the crop in the resized image.
        width_px: crop (final) width.
        height_px: crop (final) height.
    """

    resized_width_px: int
    resized_height_px: int
    crop_x_px: int
    crop_y_px: int
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        if min(self.resized_width_px, self.resized_height_px, self.width_px, self.height_px) <= 0:
            raise InvalidArgument("image_aug", "sizes must be positive")
        if not (
            0 <= self.crop_x_px <= self.resized_width_px - self.width_px
            and 0 <= self.crop_y_px <= self.resized_height_px - self.height_px
        ):
            raise InvalidArgument("image_aug", "crop window must lie inside the resized image")


@dataclass(frozen=True)
class ImageAugConfig:
    """How camera images are brought to one size (all 7 cameras share it, so they stack into a tensor).

    Each camera is scaled by `max(width_px / W, height_px / H)` (so the crop fits) times a factor drawn
    from `scale_range`, and cropped: horizontally centred, vertically centred on the principal point
    (the horizon), each jittered by up to `crop_jitter` of the slack when training.

    Attributes:
        width_px: final image width (704 in the paper's 480 x 704 setting).
        height_px: final image height.
        scale_range: extra resize factor range (>= 1); (1, 1) at evaluation.
        crop_jitter: fraction of the slack the crop may move randomly (0 at evaluation).
    """

    width_px: int = 704
    height_px: int = 480
    scale_range: tuple[float, float] = (1.0, 1.0)
    crop_jitter: float = 0.0

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise InvalidArgument("image.width_px", "final size must be positive")
        if not 1.0 <= self.scale_range[0] <= self.scale_range[1]:
            raise InvalidArgument("image.scale_range", f"need 1 <= low <= high, got {self.scale_range}")
        if not 0.0 <= self.crop_jitter <= 1.0:
            raise InvalidArgument("image.crop_jitter", "must be in [0, 1]")


def draw_image_aug(
    intrinsics: PinholeIntrinsics, config: ImageAugConfig, rng: np.random.Generator | None = None
) -> ImageAug:
    """Draw the resize/crop of one camera (deterministic when `rng` is None)."""
    factor = 1.0 if rng is None else float(rng.uniform(*config.scale_range))
    scale = max(config.width_px / intrinsics.width_px, config.height_px / intrinsics.height_px) * factor
    resized_w = max(config.width_px, round(intrinsics.width_px * scale))
    resized_h = max(config.height_px, round(intrinsics.height_px * scale))
    slack_x, slack_y = resized_w - config.width_px, resized_h - config.height_px
    centre_x = slack_x / 2
    centre_y = intrinsics.cy_px * resized_h / intrinsics.height_px - config.height_px / 2
    if rng is not None and config.crop_jitter > 0:
        centre_x += float(rng.uniform(-1, 1)) * config.crop_jitter * slack_x / 2
        centre_y += float(rng.uniform(-1, 1)) * config.crop_jitter * slack_y / 2
    return ImageAug(
        resized_width_px=resized_w,
        resized_height_px=resized_h,
        crop_x_px=int(np.clip(round(centre_x), 0, slack_x)),
        crop_y_px=int(np.clip(round(centre_y), 0, slack_y)),
        width_px=config.width_px,
        height_px=config.height_px,
    )


def augment_camera(camera: CameraFrame, aug: ImageAug) -> CameraFrame:
    """Resize and crop one camera's image, intrinsics and sparse depth consistently.

    A point at pixel (u, v) lands at (u * sx - crop_x, v * sy - crop_y) with sx, sy the resize factors;
    depth points that leave the crop are dropped, depths are unchanged (the camera does not move).
    """
    k = camera.intrinsics
    sx, sy = aug.resized_width_px / k.width_px, aug.resized_height_px / k.height_px
    intrinsics = k.resized_cropped(
        sx,
        sy,
        crop_x_px=aug.crop_x_px,
        crop_y_px=aug.crop_y_px,
        width_px=aug.width_px,
        height_px=aug.height_px,
    )
    image = None
    if camera.image is not None:
        resized = Image.fromarray(camera.image).resize(
            (aug.resized_width_px, aug.resized_height_px), Image.Resampling.BILINEAR
        )
        box = (aug.crop_x_px, aug.crop_y_px, aug.crop_x_px + aug.width_px, aug.crop_y_px + aug.height_px)
        image = np.asarray(resized.crop(box), dtype=np.uint8)
    depth = None
    if camera.depth is not None:
        uv = camera.depth.uv_px.astype(np.float64) * np.array([sx, sy]) - np.array(
            [aug.crop_x_px, aug.crop_y_px]
        )
        uv32 = uv.astype(np.float32)
        inside = (
            (uv32[:, 0] >= 0) & (uv32[:, 0] < aug.width_px) & (uv32[:, 1] >= 0) & (uv32[:, 1] < aug.height_px)
        )
        depth = SparseDepth(uv32[inside], camera.depth.depth_m[inside], aug.width_px, aug.height_px)
    return dataclasses.replace(camera, image=image, intrinsics=intrinsics, depth=depth)


@dataclass(frozen=True)
class BevAug:
    """A BEV augmentation: rotate about +z, scale isotropically, then mirror.

    The linear map is `A = F @ (scale * R(rotation_rad))` with F = diag(-1 if flip_x, -1 if flip_y, 1);
    it acts on positions, velocities and headings in the ego frame (z only scales).

    Attributes:
        rotation_rad: rotation about +z.
        scale: isotropic scale factor (> 0).
        flip_x: mirror x (front/back).
        flip_y: mirror y (left/right).
    """

    rotation_rad: float = 0.0
    scale: float = 1.0
    flip_x: bool = False
    flip_y: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rotation_rad) and math.isfinite(self.scale) and self.scale > 0):
            raise InvalidArgument("bev_aug", "rotation must be finite and scale positive")

    def linear(self) -> NDArrayF64:
        """The (3, 3) linear map A."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        flip = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0])
        out: NDArrayF64 = flip @ (self.scale * rotation)
        return out

    def matrix(self) -> NDArrayF64:
        """The (4, 4) homogeneous `aug_T_ego`."""
        out = np.eye(4)
        out[:3, :3] = self.linear()
        return out


@dataclass(frozen=True)
class BevAugConfig:
    """Ranges of the random BEV augmentation (training only).

    Attributes:
        rotation_range_rad: uniform rotation range.
        scale_range: uniform scale range.
        flip_x_prob: probability of mirroring x.
        flip_y_prob: probability of mirroring y.
    """

    rotation_range_rad: tuple[float, float] = (-math.pi / 8, math.pi / 8)
    scale_range: tuple[float, float] = (0.95, 1.05)
    flip_x_prob: float = 0.5
    flip_y_prob: float = 0.5

    def draw(self, rng: np.random.Generator) -> BevAug:
        """Draw one augmentation."""
        return BevAug(
            rotation_rad=float(rng.uniform(*self.rotation_range_rad)),
            scale=float(rng.uniform(*self.scale_range)),
            flip_x=bool(rng.random() < self.flip_x_prob),
            flip_y=bool(rng.random() < self.flip_y_prob),
        )


def augment_boxes(boxes: Boxes3D, aug: BevAug) -> Boxes3D:
    """Boxes in the augmented frame: centre and velocity by A, size by the scale, heading by A.

    The heading is the direction A maps the box's +x axis to, so mirrors are handled like rotations.
    """
    a = aug.linear()
    heading = np.stack([np.cos(boxes.yaw_rad), np.sin(boxes.yaw_rad), np.zeros(len(boxes))], axis=1)
    heading = heading @ a.T
    return dataclasses.replace(
        boxes,
        center_m=boxes.center_m @ a.T,
        size_lwh_m=boxes.size_lwh_m * aug.scale,
        yaw_rad=np.arctan2(heading[:, 1], heading[:, 0]),
        velocity_mps=boxes.velocity_mps @ a.T,
    )


def augment_polylines(polylines: MapPolylines, aug: BevAug) -> MapPolylines:
    """Polylines in the augmented frame (the xy block of A); they are not re-clipped to the region."""
    a2 = aug.linear()[:2, :2]
    points = (polylines.points_m.astype(np.float64) @ a2.T).astype(np.float32)
    return MapPolylines(points_m=points, labels=polylines.labels)


def augment_points(points: NDArrayF32, aug: BevAug) -> NDArrayF32:
    """(N, 3+F) prior points with xyz moved by A; the features are unchanged."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidArgument("prior_points", f"expected shape (N, 3+F), got {points.shape}")
    out = points.copy()
    out[:, :3] = (points[:, :3].astype(np.float64) @ aug.linear().T).astype(np.float32)
    return out


def augment_sample_bev(sample: Sample, aug: BevAug) -> Sample:
    """Apply a BEV augmentation to every label of a sample and fold it into `aug_T_ego`."""
    return dataclasses.replace(
        sample,
        boxes=None if sample.boxes is None else augment_boxes(sample.boxes, aug),
        map_polylines=None if sample.map_polylines is None else augment_polylines(sample.map_polylines, aug),
        prior_points=None if sample.prior_points is None else augment_points(sample.prior_points, aug),
        aug_T_ego=aug.matrix() @ sample.aug_matrix,
    )


def augment_sample_images(sample: Sample, augs: tuple[ImageAug, ...]) -> Sample:
    """Apply one image resize/crop per camera (in `RING_CAMERAS` order)."""
    if len(augs) != len(sample.cameras):
        raise InvalidArgument("image_augs", f"need {len(sample.cameras)} augmentations, got {len(augs)}")
    cameras = tuple(augment_camera(c, a) for c, a in zip(sample.cameras, augs, strict=True))
    return dataclasses.replace(sample, cameras=cameras)
