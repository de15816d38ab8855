"""Reader of AV2 sensor-dataset logs (real AV2 and the synthetic world) into typed `Sample`s.

The on-disk layout is `<root>/<split>/<log_id>/...` (docs/design.md §3). Files are read with the official
`av2` devkit (`AV2SensorDataLoader` for log listing, LiDAR paths, image/LiDAR synchronisation and city
name; `read_feather`; `ArgoverseStaticMap`); every failure is turned into an error that names the file.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.map.map_api import ArgoverseStaticMap
from av2.utils.io import read_feather
from PIL import Image

from priormap.data.boxes import LogAnnotations
from priormap.data.depth import project_to_camera
from priormap.data.depth_cache import CameraDepthInputs, DepthCache, depth_key
from priormap.data.mapgt import MapGTConfig, find_map_file, load_vector_map, map_polylines
from priormap.data.samples import RING_CAMERAS, Boxes3D, CameraFrame, Sample, SparseDepth
from priormap.errors import InvalidArgument, NotFound, PriormapError
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.typing import NDArrayF64, NDArrayI64, NDArrayU8

logger = logging.getLogger(__name__)
SYNC_LOGGER = "av2.utils.synchronization_database"
"""av2's logger that warns of every sweep without a ring image within its tolerance."""

POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
INTRINSICS_COLUMNS = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")
EXTRINSICS_COLUMNS = ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def read_feather_checked(path: Path, columns: tuple[str, ...] = ()) -> pd.DataFrame:
    """Read a feather file with av2's `read_feather`, checking that it exists, parses and has `columns`.

    Raises:
        NotFound: the file does not exist (the field is the path).
        InvalidArgument: the file is not a readable feather table or lacks a column.
    """
    if not path.is_file():
        raise NotFound(str(path), "file not found")
    try:
        table = read_feather(path)
    except Exception as exc:  # pyarrow raises several unrelated types for a corrupt file
        raise InvalidArgument(str(path), f"cannot read feather file: {exc}") from exc
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise InvalidArgument(str(path), f"missing columns {missing}")
    return table


@contextmanager
def _quiet_sync_warnings() -> Iterator[None]:
    """Silence av2's per-sweep synchronisation warnings while a whole log is checked."""
    sync_logger = logging.getLogger(SYNC_LOGGER)
    level = sync_logger.level
    sync_logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        sync_logger.setLevel(level)


def read_image(path: Path) -> NDArrayU8:
    """Decode a JPEG (or any image PIL reads) into an (H, W, 3) uint8 RGB array.

    Raises:
        NotFound: the file does not exist.
        InvalidArgument: the file cannot be decoded completely.
    """
    if not path.is_file():
        raise NotFound(str(path), "image file not found")
    try:
        with Image.open(path) as image:
            image.load()
            rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (OSError, SyntaxError, ValueError) as exc:
        raise InvalidArgument(str(path), f"cannot decode image: {exc}") from exc
    return rgb


def _check_image_size(path: Path, image: NDArrayU8, intrinsics: PinholeIntrinsics) -> None:
    """Raise `InvalidArgument` naming `path` when the image size differs from its calibration."""
    if image.shape[:2] != (intrinsics.height_px, intrinsics.width_px):
        raise InvalidArgument(
            str(path),
            f"image is {image.shape[1]}x{image.shape[0]} px, calibration says "
            f"{intrinsics.width_px}x{intrinsics.height_px}",
        )


class PoseTable:
    """The `city_SE3_egovehicle.feather` of one log: exact-timestamp lookup of `city_T_ego`."""

    def __init__(self, path: Path) -> None:
        """Read and validate the pose table at `path` (quaternions unit norm, values finite)."""
        table = read_feather_checked(path, POSE_COLUMNS)
        values = table.loc[:, list(POSE_COLUMNS[1:])].to_numpy(dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise InvalidArgument(str(path), "poses contain NaN or infinite values")
        self.path = path
        self.timestamps_ns: NDArrayI64 = table["timestamp_ns"].to_numpy(dtype=np.int64)
        self._values = values
        self._row = {int(t): i for i, t in enumerate(self.timestamps_ns)}
        self._cache: dict[int, SE3] = {}

    def has(self, timestamp_ns: int) -> bool:
        """Whether a pose is recorded at exactly `timestamp_ns`."""
        return int(timestamp_ns) in self._row

    def city_T_ego(self, timestamp_ns: int) -> SE3:  # noqa: N802  (dst_T_src frame name, docs/design.md §3)
        """The ego pose recorded at exactly `timestamp_ns` (AV2 records one per sensor timestamp).

        Raises:
            NotFound: no pose at that timestamp (the field is the pose file).
            InvalidArgument: the stored rotation is not a unit quaternion.
        """
        timestamp_ns = int(timestamp_ns)
        if timestamp_ns not in self._cache:
            row = self._row.get(timestamp_ns)
            if row is None:
                raise NotFound(str(self.path), f"no pose at timestamp_ns={timestamp_ns}")
            qw, qx, qy, qz, tx, ty, tz = self._values[row]
            try:
                self._cache[timestamp_ns] = SE3.from_quaternion(qw, qx, qy, qz, np.array([tx, ty, tz]))
            except InvalidArgument as exc:
                raise InvalidArgument(str(self.path), f"pose at timestamp_ns={timestamp_ns}: {exc}") from exc
        return self._cache[timestamp_ns]


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics and `ego_T_cam` of one camera, as stored in a log's `calibration/`."""

    intrinsics: PinholeIntrinsics
    ego_T_cam: SE3


def read_calibration(log_dir: Path) -> dict[str, CameraCalibration]:
    """The 7 ring cameras' calibration from `calibration/{intrinsics,egovehicle_SE3_sensor}.feather`.

    Raises:
        NotFound: a file or a ring camera's row is missing.
        InvalidArgument: a file is corrupt or holds an invalid value (the field names the file).
    """
    intrinsics_path = log_dir / "calibration" / "intrinsics.feather"
    extrinsics_path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    intrinsics = read_feather_checked(intrinsics_path, INTRINSICS_COLUMNS).set_index("sensor_name")
    extrinsics = read_feather_checked(extrinsics_path, EXTRINSICS_COLUMNS).set_index("sensor_name")
    out: dict[str, CameraCalibration] = {}
    for cam in RING_CAMERAS:
        for table, path in ((intrinsics, intrinsics_path), (extrinsics, extrinsics_path)):
            if cam not in table.index:
                raise NotFound(str(path), f"no calibration row for camera {cam}")
        k = intrinsics.loc[cam]
        e = extrinsics.loc[cam]
        try:
            out[cam] = CameraCalibration(
                intrinsics=PinholeIntrinsics(
                    fx_px=float(k["fx_px"]),
                    fy_px=float(k["fy_px"]),
                    cx_px=float(k["cx_px"]),
                    cy_px=float(k["cy_px"]),
                    width_px=int(k["width_px"]),
                    height_px=int(k["height_px"]),
                ),
                ego_T_cam=SE3.from_quaternion(
                    float(e["qw"]),
                    float(e["qx"]),
                    float(e["qy"]),
                    float(e["qz"]),
                    np.array([e["tx_m"], e["ty_m"], e["tz_m"]], dtype=np.float64),
                    field_name=f"{cam}.ego_T_cam",
                ),
            )
        except (InvalidArgument, ValueError, TypeError) as exc:
            raise InvalidArgument(str(log_dir / "calibration"), f"camera {cam}: {exc}") from exc
    return out


@dataclass(frozen=True)
class ReaderConfig:
    """What a `AV2Reader` reads per sample.

    Attributes:
        read_images: decode the 7 JPEGs (False gives `CameraFrame.image = None`).
        read_depth: project the LiDAR sweep into every camera.
        read_map: derive the map ground truth (needs the vector map).
        read_boxes: read the annotations (a log without `annotations.feather` gives `boxes = None`).
        map_gt: region and sampling of the map ground truth.
        depth_cache_dir: directory caching each sweep's sparse depth (`depth_cache.DepthCache`), so that
            a sweep is read and projected once across epochs and runs; None: project at every read.
            `default_depth_cache_dir(root)` is the conventional place.
    """

    read_images: bool = True
    read_depth: bool = True
    read_map: bool = True
    read_boxes: bool = True
    map_gt: MapGTConfig = field(default_factory=MapGTConfig)
    depth_cache_dir: Path | None = None


def default_depth_cache_dir(root: Path) -> Path:
    """The conventional depth cache of a dataset root: `<root>/.cache/depth`, beside its splits."""
    return Path(root) / ".cache" / "depth"


@dataclass
class _LogCache:
    """What is read once per log."""

    poses: PoseTable
    calibration: dict[str, CameraCalibration]
    city_name: str
    annotations: LogAnnotations | None = None
    annotations_read: bool = False
    vector_map: ArgoverseStaticMap | None = None


class AV2Reader:
    """Reads samples (one per LiDAR sweep) from `<root>/<split>/<log_id>/` in the AV2 sensor layout."""

    def __init__(self, root: Path, split: str, config: ReaderConfig | None = None) -> None:
        """Open one split directory.

        Args:
            root: dataset root holding split directories.
            split: split directory name ("train", "val", "test", or any directory, e.g. "logs").
            config: what to read per sample.

        Raises:
            NotFound: `root / split` is not a directory.
        """
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise NotFound(str(self.split_dir), "split directory not found")
        self.config = config or ReaderConfig()
        self._loader = AV2SensorDataLoader(data_dir=self.split_dir, labels_dir=self.split_dir)
        self._logs: dict[str, _LogCache] = {}
        cache_dir = self.config.depth_cache_dir
        self.depth_cache = DepthCache(Path(cache_dir)) if cache_dir is not None else None

    def log_ids(self) -> list[str]:
        """All log ids of the split, sorted."""
        return [str(log_id) for log_id in self._loader.get_log_ids()]

    def log_dir(self, log_id: str) -> Path:
        """The directory of one log.

        Raises:
            NotFound: the log does not exist in this split.
        """
        log_dir = self.split_dir / log_id
        if not log_dir.is_dir():
            raise NotFound(str(log_dir), f"log {log_id} not in split {self.split}")
        return log_dir

    def lidar_timestamps(self, log_id: str) -> list[int]:
        """The log's LiDAR sweep timestamps in chronological order (one sample each)."""
        self.log_dir(log_id)
        return [int(t) for t in self._loader.get_ordered_log_lidar_timestamps(log_id)]

    def _log(self, log_id: str) -> _LogCache:
        if log_id not in self._logs:
            log_dir = self.log_dir(log_id)
            map_file = find_map_file(log_dir)
            try:
                city_name = self._loader.get_city_name(log_id)
            except (RuntimeError, IndexError) as exc:
                raise InvalidArgument(str(map_file), "map file name carries no city name") from exc
            self._logs[log_id] = _LogCache(
                poses=PoseTable(log_dir / "city_SE3_egovehicle.feather"),
                calibration=read_calibration(log_dir),
                city_name=city_name,
            )
        return self._logs[log_id]

    def city_name(self, log_id: str) -> str:
        """The log's city code, taken by av2 from the vector-map file name."""
        return self._log(log_id).city_name

    def calibration(self, log_id: str) -> dict[str, CameraCalibration]:
        """Intrinsics and `ego_T_cam` of the 7 ring cameras."""
        return self._log(log_id).calibration

    def city_T_ego(self, log_id: str, timestamp_ns: int) -> SE3:  # noqa: N802  (dst_T_src frame name, docs/design.md §3)
        """The ego pose at exactly `timestamp_ns` (raises `NotFound` naming the pose file)."""
        return self._log(log_id).poses.city_T_ego(timestamp_ns)

    def annotations(self, log_id: str) -> LogAnnotations | None:
        """The log's annotations, or None when it has no `annotations.feather` (test split)."""
        cache = self._log(log_id)
        if not cache.annotations_read:
            path = self.log_dir(log_id) / "annotations.feather"
            if path.exists():
                cache.annotations = LogAnnotations(read_feather_checked(path), str(path))
            cache.annotations_read = True
        return cache.annotations

    def boxes(self, log_id: str, timestamp_ns: int) -> Boxes3D | None:
        """Boxes of one sweep in its ego frame, or None for an unannotated log.

        Raises:
            NotFound: the log is annotated but this sweep is not, or a pose needed for velocity is missing.
        """
        annotations = self.annotations(log_id)
        if annotations is None:
            return None
        poses = self._log(log_id).poses
        return annotations.boxes_at(timestamp_ns, poses.city_T_ego)

    def vector_map(self, log_id: str) -> ArgoverseStaticMap:
        """The log's vector map (read once)."""
        cache = self._log(log_id)
        if cache.vector_map is None:
            cache.vector_map = load_vector_map(find_map_file(self.log_dir(log_id)))
        return cache.vector_map

    def has_ring_images(self, log_id: str, lidar_timestamp_ns: int) -> bool:
        """Whether every ring camera has an image within av2's tolerance of a sweep.

        `read_sample` with `read_images` needs one per camera; StreamMapNet's AV2 converter drops the
        sweeps without one as badly synchronised.
        """
        return all(
            self._loader.get_closest_img_fpath(log_id, camera, lidar_timestamp_ns) is not None
            for camera in RING_CAMERAS
        )

    def synchronized_timestamps(self, log_id: str) -> list[int]:
        """The log's LiDAR sweeps that have an image of every ring camera (`has_ring_images`), in order."""
        with _quiet_sync_warnings():
            return [t for t in self.lidar_timestamps(log_id) if self.has_ring_images(log_id, t)]

    def image_path(self, log_id: str, camera: str, lidar_timestamp_ns: int) -> Path:
        """The image of `camera` nearest to a sweep, as av2's synchronisation database matches them.

        Raises:
            NotFound: no image of that camera within av2's tolerance (half a ring-camera frame).
        """
        path = self._loader.get_closest_img_fpath(log_id, camera, lidar_timestamp_ns)
        if path is None:
            cam_dir = self.log_dir(log_id) / "sensors" / "cameras" / camera
            raise NotFound(str(cam_dir), f"no {camera} image near lidar timestamp_ns={lidar_timestamp_ns}")
        return Path(path)

    def lidar_points(self, log_id: str, timestamp_ns: int) -> NDArrayF64:
        """(N, 3) LiDAR points of a sweep in the ego frame at the sweep time."""
        path = self._loader.get_lidar_fpath(log_id, timestamp_ns)
        table = read_feather_checked(Path(path), ("x", "y", "z"))
        points: NDArrayF64 = table.loc[:, ["x", "y", "z"]].to_numpy(dtype=np.float64)
        return points

    def _paired_image(self, log_id: str, camera: str, timestamp_ns: int) -> Path | None:
        """The image `read_sample` pairs with a sweep; None when images are not read and none is near."""
        if self.config.read_images:
            return self.image_path(log_id, camera, timestamp_ns)
        path = self._loader.get_closest_img_fpath(log_id, camera, timestamp_ns)
        return None if path is None else Path(path)

    def _camera_frame(
        self, log_id: str, camera: str, timestamp_ns: int, path: Path | None, depth: SparseDepth | None
    ) -> CameraFrame:
        """One camera of a sample: its image (when read) from `path`, calibration and sparse depth.

        Without an image file (a log without images, read with `read_images=False`) the frame takes the
        sweep's timestamp and an empty `image_path`.
        """
        calib = self._log(log_id).calibration[camera]
        image = read_image(path) if self.config.read_images and path is not None else None
        if image is not None and path is not None:
            _check_image_size(path, image, calib.intrinsics)
        return CameraFrame(
            name=camera,
            timestamp_ns=_image_timestamp(path, timestamp_ns),
            image=image,
            intrinsics=calib.intrinsics,
            ego_T_cam=calib.ego_T_cam,
            image_path="" if path is None else str(path),
            depth=depth,
        )

    def _depth_inputs(
        self, log_id: str, timestamp_ns: int, paths: dict[str, Path | None]
    ) -> tuple[CameraDepthInputs, ...]:
        """What each ring camera's sparse depth of a sweep is projected with, besides the points.

        The points are motion-compensated to the image time when a pose is recorded at it (a camera
        without an image takes the sweep's time, which leaves them where they are).
        """
        cache = self._log(log_id)
        inputs = []
        for camera in RING_CAMERAS:
            calib = cache.calibration[camera]
            image_ts = _image_timestamp(paths[camera], timestamp_ns)
            city_T_ego_cam = cache.poses.city_T_ego(image_ts) if cache.poses.has(image_ts) else None
            inputs.append(
                CameraDepthInputs(camera, calib.intrinsics, calib.ego_T_cam, image_ts, city_T_ego_cam)
            )
        return tuple(inputs)

    def _project_sweep(
        self, log_id: str, timestamp_ns: int, city_T_ego: SE3, cameras: tuple[CameraDepthInputs, ...]
    ) -> tuple[SparseDepth, ...]:
        """Read a sweep and project it into each camera."""
        points = self.lidar_points(log_id, timestamp_ns)
        return tuple(
            project_to_camera(points, cam.intrinsics, cam.ego_T_cam, city_T_ego, cam.city_T_ego_cam)
            for cam in cameras
        )

    def _sweep_depth(
        self, log_id: str, timestamp_ns: int, lidar_path: Path, city_T_ego: SE3, paths: dict[str, Path | None]
    ) -> tuple[SparseDepth, ...]:
        """Each ring camera's sparse depth of a sweep, from the depth cache when it holds the sweep.

        On a hit the sweep is not read at all: nothing else of a sample needs its points.
        """
        cameras = self._depth_inputs(log_id, timestamp_ns, paths)
        if self.depth_cache is None:
            return self._project_sweep(log_id, timestamp_ns, city_T_ego, cameras)
        key = depth_key(lidar_path, timestamp_ns, city_T_ego, cameras)  # stats the sweep before reading it
        cached = self.depth_cache.load(log_id, timestamp_ns, key, cameras)
        if cached is not None:
            return cached
        depths = self._project_sweep(log_id, timestamp_ns, city_T_ego, cameras)
        self.depth_cache.store(log_id, timestamp_ns, key, depths)
        return depths

    def read_sample(self, log_id: str, timestamp_ns: int) -> Sample:
        """Read one sample: the 7 ring images, calibration, pose, boxes, sparse depth and map GT.

        With `read_images=False` a log needs no images: a camera without one near the sweep gets a frame
        without image (see `_camera_frame`).

        Args:
            log_id: log id in this split.
            timestamp_ns: a LiDAR sweep timestamp of the log.

        Returns:
            The sample, with everything in the ego frame at `timestamp_ns`.

        Raises:
            NotFound: a file, pose or annotation the sample needs is missing, or (when images are read)
                a ring camera has no image within av2's tolerance of the sweep (`has_ring_images`).
            InvalidArgument: a file is corrupt or holds invalid values; the field or message names it.
        """
        timestamp_ns = int(timestamp_ns)
        cache = self._log(log_id)
        lidar_path = self.log_dir(log_id) / "sensors" / "lidar" / f"{timestamp_ns}.feather"
        if not lidar_path.is_file():
            raise NotFound(str(lidar_path), "no LiDAR sweep at this timestamp")
        city_T_ego = cache.poses.city_T_ego(timestamp_ns)
        paths = {cam: self._paired_image(log_id, cam, timestamp_ns) for cam in RING_CAMERAS}
        depths: tuple[SparseDepth | None, ...] = (None,) * len(RING_CAMERAS)
        if self.config.read_depth:
            depths = self._sweep_depth(log_id, timestamp_ns, lidar_path, city_T_ego, paths)
        cameras = tuple(
            self._camera_frame(log_id, cam, timestamp_ns, paths[cam], depth)
            for cam, depth in zip(RING_CAMERAS, depths, strict=True)
        )
        boxes = self.boxes(log_id, timestamp_ns) if self.config.read_boxes else None
        polylines = (
            map_polylines(self.vector_map(log_id), city_T_ego, self.config.map_gt)
            if self.config.read_map
            else None
        )
        try:
            return Sample(
                log_id=log_id,
                split=self.split,
                city_name=cache.city_name,
                timestamp_ns=timestamp_ns,
                city_T_ego=city_T_ego,
                cameras=cameras,
                boxes=boxes,
                map_polylines=polylines,
            )
        except PriormapError as exc:
            raise InvalidArgument(str(self.log_dir(log_id)), f"sample {timestamp_ns}: {exc}") from exc


def _image_timestamp(path: Path | None, sweep_timestamp_ns: int) -> int:
    """The timestamp of a paired image (its file name), or the sweep's when there is none."""
    return int(path.stem) if path is not None else sweep_timestamp_ns
