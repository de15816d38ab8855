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
from priormap.mapformat import validate_city
from priormap.typing import NDArrayF32, NDArrayU8
from priormap.v1 import perception_pb2

MAX_IMAGE_PIXELS = 4096 * 4096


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


def decode_jpeg(data: bytes, field: str) -> NDArrayU8:
    """(H, W, 3) uint8 RGB; a clear error for anything that is not a decodable image."""
    if not data:
        raise InvalidArgument(field, "empty image")
    try:
        with Image.open(io.BytesIO(data)) as image:
            if image.width * image.height > MAX_IMAGE_PIXELS:
                raise InvalidArgument(field, f"{image.width}x{image.height} image is too large")
            rgb = np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InvalidArgument(field, f"not a decodable JPEG ({exc})") from exc
    return rgb


def frame_from_request(
    request: perception_pb2.PerceiveRequest, image_hw: tuple[int, int], num_cameras: int
) -> FrameInput:
    """Validate a request and resize its images to `image_hw` (intrinsics scaled to match).

    Raises:
        InvalidArgument: naming the field (camera count or names, JPEG, calibration, pose).
    """
    validate_city(request.city)
    if request.timestamp_ns <= 0:
        raise InvalidArgument("timestamp_ns", "must be > 0")
    expected = RING_CAMERAS[:num_cameras]
    names = [c.name for c in request.cameras]
    if len(names) != num_cameras:
        raise InvalidArgument(
            "cameras", f"expected {num_cameras} cameras ({', '.join(expected)}), got {len(names)}"
        )
    if sorted(names) != sorted(expected):
        unknown = sorted(set(names) - set(expected)) or sorted(n for n in names if names.count(n) > 1)
        raise InvalidArgument("cameras", f"unexpected or repeated cameras: {', '.join(unknown)}")
    pose = wire.se3_from_proto(request.city_T_ego, "city_T_ego")
    by_name = {c.name: c for c in request.cameras}
    h, w = image_hw
    images = np.empty((num_cameras, 3, h, w), np.uint8)
    intrinsics = np.zeros((num_cameras, 3, 3), np.float32)
    extrinsics = np.zeros((num_cameras, 4, 4), np.float32)
    for i, name in enumerate(expected):
        camera = by_name[name]
        field = f"cameras[{name}]"
        rgb = decode_jpeg(camera.jpeg, f"{field}.jpeg")
        k = camera.intrinsics
        if (rgb.shape[1], rgb.shape[0]) != (k.width_px, k.height_px):
            raise InvalidArgument(
                f"{field}.intrinsics",
                f"calibration is for {k.width_px}x{k.height_px}, the image is {rgb.shape[1]}x{rgb.shape[0]}",
            )
        values = np.array([k.fx_px, k.fy_px, k.cx_px, k.cy_px])
        if not np.all(np.isfinite(values)) or k.fx_px <= 0 or k.fy_px <= 0:
            raise InvalidArgument(f"{field}.intrinsics", "focal lengths must be finite and > 0")
        ego_T_cam = wire.se3_from_proto(camera.ego_T_cam, f"{field}.ego_T_cam")
        sx, sy = w / rgb.shape[1], h / rgb.shape[0]
        resized = np.asarray(Image.fromarray(rgb).resize((w, h), Image.Resampling.BILINEAR))
        images[i] = resized.transpose(2, 0, 1)  # (3, H, W)
        # The data layer's convention (pixel i covers [i, i + 1)): a point at u moves to u * sx.
        intrinsics[i] = [[k.fx_px * sx, 0, k.cx_px * sx], [0, k.fy_px * sy, k.cy_px * sy], [0, 0, 1]]
        extrinsics[i] = ego_T_cam.as_matrix()
    threshold = float(request.score_threshold)
    if not 0 <= threshold <= 1:
        raise InvalidArgument("score_threshold", f"{threshold} is outside [0, 1]")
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
