"""A camera drive read through the data layer and grouped into chunks of posed, calibrated multi-view frames.

Notation:
    T: synchronized timestamps (frames) of a chunk.
    C: cameras per timestamp.
    V: views of a chunk, V = T * C, time-major (view t * C + c).
    M: dynamic-object boxes.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from priormap.data import RING_CAMERAS, AV2Reader, ReaderConfig, SparseDepth
from priormap.errors import InvalidArgument, NotFound
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.mapformat import validate_city
from priormap.typing import NDArrayF64, NDArrayU8

# AV2 categories of objects that move or are moved between traversals (parked cars included).
DYNAMIC_CATEGORIES: tuple[str, ...] = (
    "REGULAR_VEHICLE",
    "LARGE_VEHICLE",
    "BUS",
    "ARTICULATED_BUS",
    "BOX_TRUCK",
    "TRUCK",
    "TRUCK_CAB",
    "SCHOOL_BUS",
    "VEHICULAR_TRAILER",
    "MOTORCYCLE",
    "MOTORCYCLIST",
    "BICYCLE",
    "BICYCLIST",
    "PEDESTRIAN",
    "WHEELED_DEVICE",
    "WHEELED_RIDER",
    "WHEELCHAIR",
    "STROLLER",
    "DOG",
    "OFFICIAL_SIGNALER",
    "MESSAGE_BOARD_TRAILER",
    "RAILED_VEHICLE",
)


@dataclass(frozen=True, eq=False)
class ViewFrame:
    """One camera image of a drive with everything the builder needs about it.

    Attributes:
        camera: ring camera name.
        timestamp_ns: image capture time.
        image: (H, W, 3) uint8 RGB.
        intrinsics: pinhole intrinsics of `image`.
        city_T_cam: dataset pose of the camera (OpenCV axes: x right, y down, z forward).
        dynamic_corners_cam_m: (M, 8, 3) corners of the dynamic-object boxes in this camera's frame.
        lidar_depth: LiDAR sparse depth in this image, or None where the drive has no LiDAR.
        log_dir: the log directory (backends that read per-frame files, e.g. the oracle, use it).
    """

    camera: str
    timestamp_ns: int
    image: NDArrayU8
    intrinsics: PinholeIntrinsics
    city_T_cam: SE3
    dynamic_corners_cam_m: NDArrayF64
    lidar_depth: SparseDepth | None
    log_dir: Path

    @property
    def size_hw(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return self.intrinsics.height_px, self.intrinsics.width_px


@dataclass(frozen=True, eq=False)
class Chunk:
    """T synchronized timestamps x C cameras, time-major (`views[t * C + c]`)."""

    index: int
    timestamps_ns: tuple[int, ...]
    cameras: tuple[str, ...]
    views: tuple[ViewFrame, ...]

    def view(self, t: int, c: int) -> ViewFrame:
        """The view of camera index `c` at timestamp index `t`."""
        return self.views[t * len(self.cameras) + c]


@dataclass(frozen=True)
class DriveConfig:
    """How a drive is read.

    Attributes:
        cameras: cameras used, in this order (default: the 7 ring cameras).
        frames_per_chunk: synchronized timestamps per chunk (docs/design.md §1: 12).
        frame_stride: use every n-th LiDAR timestamp.
        max_frames: stop after this many timestamps (0: all).
        dynamic_categories: box categories masked out.
        read_lidar: project LiDAR for depth-error reporting.
    """

    cameras: tuple[str, ...] = RING_CAMERAS
    frames_per_chunk: int = 12
    frame_stride: int = 1
    max_frames: int = 0
    dynamic_categories: tuple[str, ...] = DYNAMIC_CATEGORIES
    read_lidar: bool = True

    def __post_init__(self) -> None:
        if not self.cameras:
            raise InvalidArgument("cameras", "at least one camera is needed")
        unknown = [c for c in self.cameras if c not in RING_CAMERAS]
        if unknown:
            raise InvalidArgument("cameras", f"{unknown} are not ring cameras")
        if self.frames_per_chunk < 1 or self.frame_stride < 1 or self.max_frames < 0:
            raise InvalidArgument("frames_per_chunk", "chunk size and stride must be >= 1, max_frames >= 0")


MAX_PATH_BYTES = 4096  # PATH_MAX of Linux


def check_path_text(path: Path | str, field: str) -> None:
    """Refuse a path the OS cannot take: a NUL byte, text that is not UTF-8, or more than PATH_MAX bytes.

    Raises:
        InvalidArgument: naming `field`.
    """
    text = os.fspath(path)
    if "\x00" in text:
        raise InvalidArgument(field, "contains a NUL byte")
    try:
        size = len(text.encode("utf-8"))
    except UnicodeEncodeError as exc:
        raise InvalidArgument(field, f"is not valid UTF-8 ({exc.reason})") from exc
    if size > MAX_PATH_BYTES:
        raise InvalidArgument(field, f"is {size} bytes long, more than {MAX_PATH_BYTES}")


def resolve_log_dir(log_dir: Path | str, data_roots: Sequence[Path | str]) -> Path:
    """The real path of a log directory, which must lie under one of `data_roots` (empty: any).

    Raises:
        InvalidArgument: the path is not one the OS can take, or escapes every configured root (symlinks
            resolved).
        NotFound: the directory does not exist.
    """
    check_path_text(log_dir, "log_dir")
    real = Path(os.path.realpath(log_dir))
    if data_roots:
        roots = [Path(os.path.realpath(r)) for r in data_roots]
        if not any(real == r or real.is_relative_to(r) for r in roots):
            raise InvalidArgument("log_dir", f"{log_dir} is outside the configured data roots")
    try:
        is_dir = real.is_dir()
    except OSError as exc:  # e.g. a component longer than NAME_MAX, or no permission to look
        raise InvalidArgument("log_dir", f"{log_dir} cannot be opened ({exc.strerror})") from exc
    if not is_dir:
        raise NotFound("log_dir", f"{log_dir} is not a directory")
    return real


class Drive:
    """One log (`<root>/<split>/<log_id>`), validated up front, read chunk by chunk."""

    def __init__(self, log_dir: Path, config: DriveConfig, cities: Sequence[str] = ()) -> None:
        """Open and validate a drive: poses, calibration, every camera image file, city.

        Args:
            log_dir: the log directory (already confined to the data roots).
            config: what to read.
            cities: accepted city codes (empty: any valid code).

        Raises:
            NotFound: a camera, image or pose is missing.
            InvalidArgument: a file is corrupt, a pose is NaN, or the city is unknown.
        """
        self.log_dir = Path(log_dir)
        self.config = config
        self.log_id = self.log_dir.name
        reader_cfg = ReaderConfig(
            read_images=True, read_depth=config.read_lidar, read_map=False, read_boxes=True
        )
        self.reader = AV2Reader(self.log_dir.parent.parent, self.log_dir.parent.name, reader_cfg)
        if self.log_id not in self.reader.log_ids():
            raise NotFound("log_dir", f"{self.log_dir} holds no AV2 log (no sensors/lidar sweeps)")
        city = self.reader.city_name(self.log_id)
        try:
            validate_city(city)
        except InvalidArgument as exc:
            raise InvalidArgument("city", f"log {self.log_id}: {exc.message}") from exc
        if cities and city not in cities:
            raise InvalidArgument("city", f"{city!r} is not a configured city ({', '.join(cities)})")
        self.city = city
        timestamps = self.reader.lidar_timestamps(self.log_id)[:: config.frame_stride]
        if config.max_frames:
            timestamps = timestamps[: config.max_frames]
        if not timestamps:
            raise NotFound("log_dir", f"{self.log_dir} has no LiDAR-synchronized frames")
        self.timestamps_ns: tuple[int, ...] = tuple(timestamps)
        self._validate()

    def _validate(self) -> None:
        """Every pose and every camera image of every used timestamp must exist (cheap: no decoding)."""
        calibration = self.reader.calibration(self.log_id)
        for cam in self.config.cameras:
            if cam not in calibration:
                raise NotFound("camera", f"{cam} has no calibration")
        for ts in self.timestamps_ns:
            self.reader.city_T_ego(self.log_id, ts)
            for cam in self.config.cameras:
                path = self.reader.image_path(self.log_id, cam, ts)
                if not path.is_file():
                    raise NotFound(str(path), "image file not found")

    @property
    def num_chunks(self) -> int:
        """Chunks of `frames_per_chunk` timestamps (the last one may be shorter)."""
        return math.ceil(len(self.timestamps_ns) / self.config.frames_per_chunk)

    @property
    def time_span_ns(self) -> tuple[int, int]:
        """(first, last) timestamp used."""
        return self.timestamps_ns[0], self.timestamps_ns[-1]

    def chunks(self) -> Iterator[Chunk]:
        """The drive's chunks in time order, read lazily."""
        k = self.config.frames_per_chunk
        for index in range(self.num_chunks):
            stamps = self.timestamps_ns[index * k : (index + 1) * k]
            views: list[ViewFrame] = []
            for ts in stamps:
                views.extend(self._views_at(ts))
            yield Chunk(index, tuple(stamps), self.config.cameras, tuple(views))

    def _views_at(self, timestamp_ns: int) -> list[ViewFrame]:
        sample = self.reader.read_sample(self.log_id, timestamp_ns)
        by_name = {c.name: c for c in sample.cameras}
        boxes = sample.boxes
        corners_ego = np.zeros((0, 8, 3))
        if boxes is not None and len(boxes):
            dynamic = np.array([c in self.config.dynamic_categories for c in boxes.category], dtype=bool)
            corners_ego = boxes.corners_m()[dynamic]  # (M, 8, 3)
        views = []
        for cam in self.config.cameras:
            frame = by_name[cam]
            assert frame.image is not None  # read_images=True
            try:
                city_T_ego_cam = self.reader.city_T_ego(self.log_id, frame.timestamp_ns)
            except NotFound:
                city_T_ego_cam = sample.city_T_ego  # real AV2: images are not at LiDAR times
            city_T_cam = city_T_ego_cam @ frame.ego_T_cam
            cam_T_ego_sample = city_T_cam.inverse() @ sample.city_T_ego
            corners_cam = cam_T_ego_sample.transform_points(corners_ego.reshape(-1, 3)).reshape(-1, 8, 3)
            views.append(
                ViewFrame(
                    camera=cam,
                    timestamp_ns=frame.timestamp_ns,
                    image=frame.image,
                    intrinsics=frame.intrinsics,
                    city_T_cam=city_T_cam,
                    dynamic_corners_cam_m=corners_cam,
                    lidar_depth=frame.depth,
                    log_dir=self.log_dir,
                )
            )
        return views
