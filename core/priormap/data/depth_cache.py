"""On-disk cache of each LiDAR sweep's sparse depth in the ring cameras (the LSS depth targets).

An entry is one `.npz` per sweep, `<cache>/<log_id>/<lidar timestamp_ns>.npz`, holding every
camera's `SparseDepth` in its original image (before any augmentation) and the key it was computed for.
One file per sweep because a sample reads one sweep: workers reading in random order need no lock or
read-modify-write of a shared file, an entry is replaced by one rename, and a bad file costs one sweep.
Entries are stored uncompressed: zlib shrinks pixel coordinates and depths by only ~14% and makes a read
~8x slower (13.5 ms against 1.7 ms for a 114k-point sweep), and read time is what the cache is for. The
zip's CRC still catches a damaged entry.

The key is a digest of everything the projection depends on (`depth_key`). An entry whose key differs,
or that cannot be read or validated, is a miss: the caller recomputes it and stores it anew. A write
goes to a temporary file in the entry's directory, renamed into place, so a reader never sees a partial
entry and writers racing on one entry leave one complete entry.

Notation:
    C: number of cameras of an entry.
    N: number of depth points of all cameras of an entry together.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import functools
import hashlib
import inspect
import logging
import os
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from priormap import geometry
from priormap.data import depth
from priormap.data.samples import SparseDepth
from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics

logger = logging.getLogger(__name__)

CACHE_FORMAT = 1
"""Version of the entry layout; bump it when the arrays of an entry change."""

_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error)
"""What numpy's `.npz` reader raises on a truncated, corrupt or foreign file (`InvalidArgument` included)."""


@dataclass(frozen=True)
class CameraDepthInputs:
    """What one camera's sparse depth of a sweep is computed from, besides the points.

    Attributes:
        name: ring camera name.
        intrinsics: the camera's intrinsics (original image).
        ego_T_cam: the camera's pose in the ego frame.
        image_timestamp_ns: the paired image's timestamp (the sweep's when there is none).
        city_T_ego_cam: ego pose at the image time, or None when not motion-compensated.
    """

    name: str
    intrinsics: PinholeIntrinsics
    ego_T_cam: SE3
    image_timestamp_ns: int
    city_T_ego_cam: SE3 | None


@functools.cache
def projection_code_digest() -> str:
    """A digest of the source of the projection (`depth.py`) and of the transforms it uses (`geometry.py`).

    Any edit of either, even of a comment, changes every key: entries are recomputed rather than risk
    serving targets of older code.
    """
    digest = hashlib.blake2b(digest_size=16)
    for module in (depth, geometry):
        try:
            digest.update(inspect.getsource(module).encode())
        except (OSError, TypeError):  # no source shipped: only CACHE_FORMAT then tells code versions apart
            digest.update(module.__name__.encode())
    return digest.hexdigest()


def _pose_values(pose: SE3 | None) -> tuple[float, ...] | None:
    """The 12 values of a pose as exact Python floats (repr round-trips them), or None."""
    if pose is None:
        return None
    return (*pose.rotation.ravel().tolist(), *pose.translation.tolist())


def sweep_fingerprint(path: Path) -> tuple[int, int]:
    """(size, mtime in ns) of a sweep file: changes when the file is rewritten, without reading it.

    Raises:
        FileNotFoundError: the file does not exist.
    """
    stat = path.stat()
    return stat.st_size, stat.st_mtime_ns


def depth_key(
    sweep_path: Path,
    timestamp_ns: int,
    city_T_ego_lidar: SE3,
    cameras: Sequence[CameraDepthInputs],
) -> str:
    """The key of a sweep's sparse depth: a digest of every input of `project_to_camera` for each camera.

    It covers the sweep file (`sweep_fingerprint`: a sweep rewritten in place with the same size and the
    same nanosecond mtime would go unnoticed), the sweep and image timestamps, both poses of the motion
    compensation, each camera's intrinsics and extrinsics, `MIN_DEPTH_M`, the projection's code, numpy's
    version and `CACHE_FORMAT`.
    """
    material = (
        CACHE_FORMAT,
        projection_code_digest(),
        np.__version__,
        repr(depth.MIN_DEPTH_M),
        sweep_fingerprint(sweep_path),
        int(timestamp_ns),
        _pose_values(city_T_ego_lidar),
        tuple(
            (
                cam.name,
                (
                    cam.intrinsics.fx_px,
                    cam.intrinsics.fy_px,
                    cam.intrinsics.cx_px,
                    cam.intrinsics.cy_px,
                    cam.intrinsics.width_px,
                    cam.intrinsics.height_px,
                ),
                _pose_values(cam.ego_T_cam),
                int(cam.image_timestamp_ns),
                _pose_values(cam.city_T_ego_cam),
            )
            for cam in cameras
        ),
    )
    return hashlib.blake2b(repr(material).encode(), digest_size=20).hexdigest()


class DepthCache:
    """A directory of per-sweep sparse-depth entries (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        """Use `root` (created on the first write) as the cache directory."""
        self.root = Path(root)
        self._warned_write = False

    def entry_path(self, log_id: str, timestamp_ns: int) -> Path:
        """The file of one sweep's entry."""
        return self.root / log_id / f"{int(timestamp_ns)}.npz"

    def load(
        self, log_id: str, timestamp_ns: int, key: str, cameras: Sequence[CameraDepthInputs]
    ) -> tuple[SparseDepth, ...] | None:
        """The cached depth of each of `cameras`, in order; None when absent, stale or unreadable."""
        path = self.entry_path(log_id, timestamp_ns)
        try:
            with np.load(path, allow_pickle=False) as entry:
                if str(entry["key"]) != key:
                    return None
                return _unpack(entry, cameras)
        except (FileNotFoundError, NotADirectoryError):
            return None
        except _READ_ERRORS as exc:
            logger.warning("depth cache entry %s is unreadable, recomputing it: %s", path, exc)
            return None

    def store(self, log_id: str, timestamp_ns: int, key: str, depths: Sequence[SparseDepth]) -> bool:
        """Write one sweep's entry atomically; False (with one warning per cache) when it cannot be written.

        A cache that cannot be written (read-only, full disk) slows reads down but does not fail them.
        """
        path = self.entry_path(log_id, timestamp_ns)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            _write_atomically(path, _pack(key, depths))
        except OSError as exc:
            if not self._warned_write:
                logger.warning("cannot write the depth cache at %s, reading without it: %s", self.root, exc)
                self._warned_write = True
            return False
        return True


def _pack(key: str, depths: Sequence[SparseDepth]) -> dict[str, np.ndarray]:
    """The arrays of an entry: all cameras' points concatenated, with per-camera counts and image sizes."""
    return {
        "key": np.array(key),
        "counts": np.array([d.depth_m.shape[0] for d in depths], dtype=np.int64),  # (C,)
        "sizes": np.array([(d.width_px, d.height_px) for d in depths], dtype=np.int64).reshape(
            -1, 2
        ),  # (C, 2)
        "uv_px": np.concatenate([d.uv_px for d in depths]).reshape(-1, 2),  # (N, 2) float32
        "depth_m": np.concatenate([d.depth_m for d in depths]),  # (N,) float32
    }


def _unpack(entry: np.lib.npyio.NpzFile, cameras: Sequence[CameraDepthInputs]) -> tuple[SparseDepth, ...]:
    """Split an entry's arrays into one validated `SparseDepth` per camera.

    Raises:
        InvalidArgument: the arrays do not fit the cameras (SparseDepth checks bounds and positivity).
    """
    counts, sizes, uv, depth_m = entry["counts"], entry["sizes"], entry["uv_px"], entry["depth_m"]
    expected_sizes = [(c.intrinsics.width_px, c.intrinsics.height_px) for c in cameras]
    if counts.shape != (len(cameras),) or sizes.tolist() != [list(s) for s in expected_sizes]:
        raise InvalidArgument("depth cache", "entry does not match the cameras")
    if uv.dtype != np.float32 or depth_m.dtype != np.float32 or uv.shape != (int(counts.sum()), 2):
        raise InvalidArgument("depth cache", "entry arrays have the wrong dtype or length")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return tuple(
        SparseDepth(uv[lo:hi], depth_m[lo:hi], width, height)
        for lo, hi, (width, height) in zip(bounds[:-1], bounds[1:], expected_sizes, strict=True)
    )


def _write_atomically(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an `.npz` to a temporary file beside `path`, then rename it onto `path`."""
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as file:
            np.savez(file, **arrays)  # type: ignore[arg-type]  # numpy stubs want **ArrayLike kwargs
        tmp.chmod(0o644)  # mkstemp makes it private; an entry is as readable as the data it derives from
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
