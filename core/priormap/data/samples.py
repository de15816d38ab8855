"""Typed, frozen containers for one multi-camera sample of an AV2-layout drive.

Notation:
    C: number of cameras in a sample (7 ring cameras).
    H, W: image height and width in pixels.
    M: number of 3D boxes.
    P: number of map polylines.
    K: number of points per polyline (20 by default).
    N: number of points (LiDAR depth points of one camera, or prior-map points).
    F: number of prior-point feature channels after xyz (the "C" of an (N, 3+C) prior array).
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.typing import NDArrayAny, NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI64, NDArrayU8

RING_CAMERAS: Final[tuple[str, ...]] = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_side_left",
    "ring_side_right",
    "ring_rear_left",
    "ring_rear_right",
)
"""The 7 ring cameras in the order every sample, tensor and config uses."""

MAP_CLASSES: Final[tuple[str, ...]] = ("ped_crossing", "divider", "boundary")
"""Map element classes; the index is the label (StreamMapNet `cat2id`)."""


def _readonly(array: NDArrayAny, dtype: type, shape: tuple[int | None, ...], field: str) -> NDArrayAny:
    """Copy `array` to `dtype`, check its shape (None = any length) and finiteness, and freeze it."""
    out: NDArrayAny = np.array(array, dtype=dtype)
    if out.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, out.shape, strict=False)
    ):
        raise InvalidArgument(field, f"expected shape {shape}, got {out.shape}")
    if np.issubdtype(out.dtype, np.floating) and not np.all(np.isfinite(out)):
        raise InvalidArgument(field, "contains NaN or infinite values")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class SparseDepth:
    """LiDAR points projected into one camera: pixel positions and depth along the optical axis.

    Attributes:
        uv_px: (N, 2) float32 pixel coordinates (u right, v down), each inside [0, W) x [0, H); pixel
            (i, j) covers [i, i + 1) x [j, j + 1).
        depth_m: (N,) float32 depth along the camera's optical axis (camera-frame z), > 0.
        width_px: image width the pixels refer to.
        height_px: image height the pixels refer to.
    """

    uv_px: NDArrayF32
    depth_m: NDArrayF32
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        uv = _readonly(self.uv_px, np.float32, (None, 2), "uv_px")
        depth = _readonly(self.depth_m, np.float32, (uv.shape[0],), "depth_m")
        if np.any(depth <= 0):
            raise InvalidArgument("depth_m", "depths must be positive")
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < self.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height_px)
        if not np.all(inside):
            raise InvalidArgument("uv_px", f"{int((~inside).sum())} points lie outside the image")
        object.__setattr__(self, "uv_px", uv)
        object.__setattr__(self, "depth_m", depth)

    def to_dense(self) -> NDArrayF32:
        """An (H, W) float32 depth image, 0 where no point falls; the nearest point wins a pixel."""
        dense = np.zeros((self.height_px, self.width_px), dtype=np.float32)
        if self.depth_m.size == 0:
            return dense
        cols = np.floor(self.uv_px[:, 0]).astype(np.int64)
        rows = np.floor(self.uv_px[:, 1]).astype(np.int64)
        order = np.argsort(-self.depth_m, kind="stable")  # far first, so the nearest is written last
        dense[rows[order], cols[order]] = self.depth_m[order]
        return dense


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera image of a sample with its calibration.

    Attributes:
        name: ring camera name (one of `RING_CAMERAS`).
        timestamp_ns: capture time of the image (the sample's LiDAR time when read without images
            from a log with no image of this camera near the sweep).
        image: (H, W, 3) uint8 RGB image, or None when the sample was read without images.
        intrinsics: pinhole intrinsics for this image (after any resize/crop).
        ego_T_cam: pose of the camera in the ego frame at the sample's (LiDAR) timestamp (rigid).
        image_path: the file the image came from ("" for synthetic tensors and when there is none).
        depth: LiDAR sparse depth for this camera, or None when not read.
    """

    name: str
    timestamp_ns: int
    image: NDArrayU8 | None
    intrinsics: PinholeIntrinsics
    ego_T_cam: SE3
    image_path: str = ""
    depth: SparseDepth | None = None

    def __post_init__(self) -> None:
        if self.name not in RING_CAMERAS:
            raise InvalidArgument("name", f"{self.name!r} is not a ring camera")
        if self.image is not None:
            image = np.asarray(self.image)
            expected = (self.intrinsics.height_px, self.intrinsics.width_px, 3)
            if image.dtype != np.uint8 or image.shape != expected:
                raise InvalidArgument(
                    f"{self.name}.image", f"expected uint8 {expected}, got {image.dtype} {image.shape}"
                )
        if self.depth is not None and (
            self.depth.width_px != self.intrinsics.width_px
            or self.depth.height_px != self.intrinsics.height_px
        ):
            raise InvalidArgument(f"{self.name}.depth", "depth image size differs from the intrinsics")


@dataclass(frozen=True, eq=False)
class Boxes3D:
    """3D boxes of one sample in the ego frame (AV2: x forward, y left, z up).

    Attributes:
        center_m: (M, 3) float64 box centres.
        size_lwh_m: (M, 3) float64 length (along the heading), width, height.
        yaw_rad: (M,) float64 heading about +z, in (-pi, pi].
        velocity_mps: (M, 3) float64 velocity in the ego frame, from track finite differences.
        velocity_valid: (M,) bool, False where the track has no neighbouring annotated sweep (velocity 0).
        category: (M,) AV2 category names.
        track_id: (M,) AV2 track uuids.
        num_interior_pts: (M,) int64 LiDAR points inside each box (AV2's `num_interior_pts`; -1 if unknown).
    """

    center_m: NDArrayF64
    size_lwh_m: NDArrayF64
    yaw_rad: NDArrayF64
    velocity_mps: NDArrayF64
    velocity_valid: NDArrayBool
    category: tuple[str, ...]
    track_id: tuple[str, ...]
    num_interior_pts: NDArrayI64

    def __post_init__(self) -> None:
        center = _readonly(self.center_m, np.float64, (None, 3), "boxes.center_m")
        m = center.shape[0]
        size = _readonly(self.size_lwh_m, np.float64, (m, 3), "boxes.size_lwh_m")
        if np.any(size <= 0):
            raise InvalidArgument("boxes.size_lwh_m", "box sizes must be positive")
        yaw = _readonly(self.yaw_rad, np.float64, (m,), "boxes.yaw_rad")
        velocity = _readonly(self.velocity_mps, np.float64, (m, 3), "boxes.velocity_mps")
        valid = _readonly(self.velocity_valid, np.bool_, (m,), "boxes.velocity_valid")
        interior = _readonly(self.num_interior_pts, np.int64, (m,), "boxes.num_interior_pts")
        if len(self.category) != m or len(self.track_id) != m:
            raise InvalidArgument("boxes.category", f"expected {m} categories and track ids")
        for name, value in (
            ("center_m", center),
            ("size_lwh_m", size),
            ("yaw_rad", yaw),
            ("velocity_mps", velocity),
            ("velocity_valid", valid),
            ("num_interior_pts", interior),
        ):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "category", tuple(str(c) for c in self.category))
        object.__setattr__(self, "track_id", tuple(str(t) for t in self.track_id))

    def __len__(self) -> int:
        return int(self.center_m.shape[0])

    def take(self, keep: NDArrayBool) -> Boxes3D:
        """The boxes where the (M,) mask `keep` is True, in order."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (len(self),):
            raise InvalidArgument("keep", f"expected ({len(self)},) bools, got shape {keep.shape}")
        idx = np.flatnonzero(keep)
        return Boxes3D(
            self.center_m[idx],
            self.size_lwh_m[idx],
            self.yaw_rad[idx],
            self.velocity_mps[idx],
            self.velocity_valid[idx],
            tuple(self.category[i] for i in idx),
            tuple(self.track_id[i] for i in idx),
            self.num_interior_pts[idx],
        )

    @classmethod
    def empty(cls) -> Boxes3D:
        """No boxes."""
        return cls(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros(0, dtype=bool),
            (),
            (),
            np.zeros(0, dtype=np.int64),
        )

    def corners_m(self) -> NDArrayF64:
        """(M, 8, 3) box corners in the ego frame, in av2's `Cuboid.vertices_m` order.

        Order: front-left-top, front-right-top, front-right-bottom, front-left-bottom, then the same four
        at the back ("front" is +x of the box, "left" +y).
        """
        signs = np.array(
            [
                [1, 1, 1],
                [1, -1, 1],
                [1, -1, -1],
                [1, 1, -1],
                [-1, 1, 1],
                [-1, -1, 1],
                [-1, -1, -1],
                [-1, 1, -1],
            ],
            dtype=np.float64,
        )
        local = signs[None, :, :] * (self.size_lwh_m[:, None, :] / 2.0)  # (M, 8, 3)
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        corners: NDArrayF64 = np.stack([x, y, local[..., 2]], axis=-1) + self.center_m[:, None, :]
        return corners


@dataclass(frozen=True, eq=False)
class MapPolylines:
    """Ground-truth vectorised map elements of one sample in the ego frame (x forward, y left).

    Attributes:
        points_m: (P, K, 2) float32 polyline vertices, evenly spaced by arc length; a ped crossing is
            closed (first point equals last point) unless the region edge cut it into a single open
            piece (`mapgt.get_ped_crossing_contour`).
        labels: (P,) int64 index into `MAP_CLASSES`.
    """

    points_m: NDArrayF32
    labels: NDArrayI64

    def __post_init__(self) -> None:
        points = _readonly(self.points_m, np.float32, (None, None, 2), "map.points_m")
        labels = _readonly(self.labels, np.int64, (points.shape[0],), "map.labels")
        if np.any((labels < 0) | (labels >= len(MAP_CLASSES))):
            raise InvalidArgument("map.labels", f"labels must index {MAP_CLASSES}")
        object.__setattr__(self, "points_m", points)
        object.__setattr__(self, "labels", labels)

    def __len__(self) -> int:
        return int(self.points_m.shape[0])

    def of_class(self, name: str) -> NDArrayF32:
        """(P_c, K, 2) polylines of one class."""
        out: NDArrayF32 = self.points_m[self.labels == MAP_CLASSES.index(name)]
        return out


@dataclass(frozen=True, eq=False)
class Sample:
    """One training/evaluation sample: a LiDAR sweep time with its 7 ring-camera images and labels.

    After a BEV augmentation, boxes, polylines and prior points are expressed in the augmented ego frame
    `aug = aug_T_ego @ ego` (a rotation about z, an isotropic scale and optional mirror, so not always rigid);
    `city_T_ego` and each camera's rigid `ego_T_cam` stay the physical ones, and `aug_T_cam(i)` gives the
    matrix that maps camera points into the frame the labels live in.

    Attributes:
        log_id: AV2 log id.
        split: split directory name (e.g. "train", "val").
        city_name: AV2 city code (e.g. "PIT").
        timestamp_ns: LiDAR sweep timestamp that keys the sample.
        city_T_ego: ego pose at `timestamp_ns`.
        cameras: C camera frames in `RING_CAMERAS` order.
        boxes: 3D boxes in the (augmented) ego frame, or None for unannotated (test) logs.
        map_polylines: map ground truth in the (augmented) ego frame, or None when not read.
        prior_points: (N, 3+F) float32 prior-map points, xyz in the (augmented) ego frame, or None.
        aug_T_ego: (4, 4) float64 BEV augmentation; identity when not augmented.
    """

    log_id: str
    split: str
    city_name: str
    timestamp_ns: int
    city_T_ego: SE3
    cameras: tuple[CameraFrame, ...]
    boxes: Boxes3D | None
    map_polylines: MapPolylines | None
    prior_points: NDArrayF32 | None = None
    aug_T_ego: NDArrayF64 | None = None

    def __post_init__(self) -> None:
        names = tuple(c.name for c in self.cameras)
        if names != RING_CAMERAS:
            raise InvalidArgument("cameras", f"expected cameras {RING_CAMERAS}, got {names}")
        if self.prior_points is not None:
            prior = np.array(self.prior_points, dtype=np.float32)
            if prior.ndim != 2 or prior.shape[1] < 3:
                raise InvalidArgument("prior_points", f"expected shape (N, 3+F), got {prior.shape}")
            prior.setflags(write=False)
            object.__setattr__(self, "prior_points", prior)
        aug = (
            np.eye(4)
            if self.aug_T_ego is None
            else _readonly(self.aug_T_ego, np.float64, (4, 4), "aug_T_ego")
        )
        if not np.allclose(aug[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidArgument("aug_T_ego", "last row must be [0, 0, 0, 1]")
        aug.setflags(write=False)
        object.__setattr__(self, "aug_T_ego", aug)

    @property
    def aug_matrix(self) -> NDArrayF64:
        """The (4, 4) BEV augmentation `aug_T_ego` (identity when not augmented)."""
        assert self.aug_T_ego is not None  # set in __post_init__
        return self.aug_T_ego

    def aug_T_cam(self, index: int) -> NDArrayF64:  # noqa: N802  (dst_T_src frame name, docs/design.md §3)
        """(4, 4) matrix mapping camera `index`'s frame into the frame the labels live in."""
        out: NDArrayF64 = self.aug_matrix @ self.cameras[index].ego_T_cam.as_matrix()
        return out
