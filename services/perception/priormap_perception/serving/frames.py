"""Validation and decoding of inference requests into the arrays the model reads."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from priormap import wire
from priormap.data.samples import RING_CAMERAS
from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import MAX_ABS_COORD_M, validate_city
from priormap.typing import NDArrayF32, NDArrayU8
from priormap.v1 import common_pb2, perception_pb2

MAX_IMAGE_PIXELS = 4096 * 4096
# A camera sits on its vehicle; focal lengths and principal points of any real camera are far below this.
MAX_CAMERA_OFFSET_M = 100.0
MAX_INTRINSIC_PX = 1.0e6
# Start-of-frame markers that carry the image size (SOF0..SOF15 without DHT, JPG and DAC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD9)})


@dataclass(frozen=True, eq=False)
class FrameInput:
    """One multi-camera frame, resized to the network input.

    Notation: N cameras (in RING_CAMERAS order), H x W network input.

    Attributes:
        vehicle_id: the caller's vehicle (stream key).
        log_id: the current drive (excluded from the prior).
        city: city code.
        timestamp_ns: frame time.
        city_T_ego: ego pose.
        images: (N, 3, H, W) uint8.
        intrinsics: (N, 3, 3) float32 of the resized images.
        ego_T_cam: (N, 4, 4) float32.
        use_prior: whether the caller allows the prior.
        score_threshold: 0 for the service default.
    """

    vehicle_id: str
    log_id: str
    city: str
    timestamp_ns: int
    city_T_ego: SE3
    images: NDArrayU8
    intrinsics: NDArrayF32
    ego_T_cam: NDArrayF32
    use_prior: bool
    score_threshold: float


def declared_jpeg_size(data: bytes, field: str) -> tuple[int, int]:
    """(width, height) that a JPEG's start-of-frame header declares, read without decoding anything.

    Raises:
        InvalidArgument: the bytes are not a JPEG or declare no size before the image data.
    """
    if data[:2] != b"\xff\xd8":
        raise InvalidArgument(field, "not a JPEG (no start-of-image marker)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise InvalidArgument(field, f"not a decodable JPEG (no marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE_MARKERS:
            i += 2
            continue
        if marker == 0xDA:  # start of scan: the size should have come before
            break
        if marker in _SOF_MARKERS and i + 9 <= len(data):
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            if width == 0 or height == 0:
                raise InvalidArgument(field, f"declares a {width}x{height} image")
            return width, height
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    raise InvalidArgument(field, "not a decodable JPEG (no frame header)")


def decode_jpeg(data: bytes, field: str, max_pixels: int = MAX_IMAGE_PIXELS) -> NDArrayU8:
    """(H, W, 3) uint8 RGB; a clear error for anything that is not a decodable JPEG of at most `max_pixels`.

    The size the header declares is checked before any pixel is decoded, so a small file that declares a
    huge image (a decompression bomb) costs nothing.
    """
    if not data:
        raise InvalidArgument(field, "empty image")
    width, height = declared_jpeg_size(data, field)
    if width * height > max_pixels:
        raise InvalidArgument(field, f"{width}x{height} image is too large (at most {max_pixels} px)")
    try:
        with Image.open(io.BytesIO(data), formats=["JPEG"]) as image:
            if image.width * image.height > max_pixels:
                raise InvalidArgument(field, f"{image.width}x{image.height} image is too large")
            rgb = np.asarray(image.convert("RGB"))
    except Image.DecompressionBombError as exc:  # PIL's own limit, should a header say more than ours saw
        raise InvalidArgument(field, f"image is too large ({exc})") from exc
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InvalidArgument(field, f"not a decodable JPEG ({exc})") from exc
    return rgb


def _check_camera(camera: perception_pb2.CameraImage, field: str) -> SE3:
    """Calibration of one camera within physical bounds; returns its validated `ego_T_cam`."""
    k = camera.intrinsics
    values = np.array([k.fx_px, k.fy_px, k.cx_px, k.cy_px])
    if not np.all(np.isfinite(values)) or k.fx_px <= 0 or k.fy_px <= 0:
        raise InvalidArgument(f"{field}.intrinsics", "focal lengths must be finite and > 0")
    if np.any(np.abs(values) > MAX_INTRINSIC_PX):
        raise InvalidArgument(f"{field}.intrinsics", f"values beyond +-{MAX_INTRINSIC_PX:g} px")
    ego_T_cam = wire.se3_from_proto(camera.ego_T_cam, f"{field}.ego_T_cam")
    if np.any(np.abs(ego_T_cam.translation) > MAX_CAMERA_OFFSET_M):
        raise InvalidArgument(
            f"{field}.ego_T_cam.translation", f"a camera more than {MAX_CAMERA_OFFSET_M:g} m from the ego"
        )
    return ego_T_cam


def _check_pose(message: common_pb2.SE3) -> SE3:
    """The ego pose, inside the world that a map can hold (`mapformat.MAX_ABS_COORD_M`)."""
    pose = wire.se3_from_proto(message, "city_T_ego")
    if np.any(np.abs(pose.translation) > MAX_ABS_COORD_M):
        raise InvalidArgument(
            "city_T_ego.translation", f"{pose.translation.tolist()} is beyond +-{MAX_ABS_COORD_M:g} m"
        )
    return pose


def frame_from_request(
    request: perception_pb2.PerceiveRequest,
    image_hw: tuple[int, int],
    num_cameras: int,
    max_image_pixels: int = MAX_IMAGE_PIXELS,
) -> FrameInput:
    """Validate a request and resize its images to `image_hw` (intrinsics scaled to match).

    Everything but the images is checked first, and each image's declared size before it is decoded.

    Raises:
        InvalidArgument: naming the field (camera count or names, JPEG, calibration, pose).
    """
    validate_city(request.city)
    if request.timestamp_ns <= 0:
        raise InvalidArgument("timestamp_ns", "must be > 0")
    threshold = float(request.score_threshold)
    if not 0 <= threshold <= 1:
        raise InvalidArgument("score_threshold", f"{threshold} is outside [0, 1]")
    expected = RING_CAMERAS[:num_cameras]
    names = [c.name for c in request.cameras]
    if len(names) != num_cameras:
        raise InvalidArgument(
            "cameras", f"expected {num_cameras} cameras ({', '.join(expected)}), got {len(names)}"
        )
    if sorted(names) != sorted(expected):
        unknown = sorted(set(names) - set(expected)) or sorted(n for n in names if names.count(n) > 1)
        raise InvalidArgument("cameras", f"unexpected or repeated cameras: {', '.join(unknown)}")
    pose = _check_pose(request.city_T_ego)
    by_name = {c.name: c for c in request.cameras}
    poses = {name: _check_camera(by_name[name], f"cameras[{name}]") for name in expected}
    h, w = image_hw
    images = np.empty((num_cameras, 3, h, w), np.uint8)
    intrinsics = np.zeros((num_cameras, 3, 3), np.float32)
    extrinsics = np.zeros((num_cameras, 4, 4), np.float32)
    for i, name in enumerate(expected):
        camera = by_name[name]
        field = f"cameras[{name}]"
        k = camera.intrinsics
        declared = declared_jpeg_size(camera.jpeg, f"{field}.jpeg") if camera.jpeg else (0, 0)
        if camera.jpeg and declared != (k.width_px, k.height_px):
            raise InvalidArgument(
                f"{field}.intrinsics",
                f"calibration is for {k.width_px}x{k.height_px}, the image is {declared[0]}x{declared[1]}",
            )
        rgb = decode_jpeg(camera.jpeg, f"{field}.jpeg", max_image_pixels)
        sx, sy = w / rgb.shape[1], h / rgb.shape[0]
        resized = np.asarray(Image.fromarray(rgb).resize((w, h), Image.Resampling.BILINEAR))
        images[i] = resized.transpose(2, 0, 1)  # (3, H, W)
        calibration = wire.intrinsics_from_proto(k, f"{field}.intrinsics")
        # The data layer's convention (pixel i covers [i, i + 1)): a point at u moves to u * sx.
        scaled = calibration.resized_cropped(sx, sy, crop_x_px=0, crop_y_px=0, width_px=w, height_px=h)
        intrinsics[i] = scaled.K
        extrinsics[i] = poses[name].as_matrix()
    return FrameInput(
        vehicle_id=request.vehicle_id,
        log_id=request.log_id,
        city=request.city,
        timestamp_ns=int(request.timestamp_ns),
        city_T_ego=pose,
        images=images,
        intrinsics=intrinsics,
        ego_T_cam=extrinsics,
        use_prior=request.prior_mode != perception_pb2.PRIOR_MODE_OFF,
        score_threshold=threshold,
    )
