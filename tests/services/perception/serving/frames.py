"""Frames of the perception-service tests: random JPEGs from seven ring cameras around a moving ego."""

from __future__ import annotations

import base64
import io

import numpy as np
from PIL import Image

from priormap.data.samples import RING_CAMERAS
from priormap.geometry import SE3, PinholeIntrinsics
from priormap_client.perception import CameraInput, FrameRequest

T0 = 1_700_000_000 * 10**9 + 10 * 86_400 * 10**9  # ten days after the map drives


def _jpeg(rng: np.random.Generator, w: int = 96, h: int = 64) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(buffer, format="JPEG")
    return buffer.getvalue()


def _frame(i: int, *, vehicle: str = "veh-1", cameras=None, ts=None, use_prior=True, log_id="log-live"):
    rng = np.random.default_rng(i)
    yaw = [0.0, 0.9, -0.9, 1.57, -1.57, 2.4, -2.4]
    cams = (
        cameras
        if cameras is not None
        else tuple(
            CameraInput(
                name,
                _jpeg(rng),
                PinholeIntrinsics(fx_px=80.0, fy_px=80.0, cx_px=48.0, cy_px=32.0, width_px=96, height_px=64),
                SE3.from_yaw(yaw[k], np.array([1.0, 0.0, 1.6])).compose(
                    SE3(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float), np.zeros(3))
                ),
            )
            for k, name in enumerate(RING_CAMERAS)
        )
    )
    return FrameRequest(
        vehicle,
        log_id,
        "SYN",
        ts if ts is not None else T0 + i * 100_000_000,
        SE3.from_yaw(0.1 * i, np.array([2.0 * i, 1.0, 0.0])),
        cams,
        use_prior,
    )


def _pose_json(pose: SE3) -> dict:
    return {"rotation": pose.rotation.ravel().tolist(), "translation_m": pose.translation.tolist()}


def rest_body(frame: FrameRequest) -> dict:
    """The JSON body of `POST /v1/perceive` for a frame."""
    return {
        "vehicle_id": frame.vehicle_id,
        "log_id": frame.log_id,
        "city": frame.city,
        "timestamp_ns": frame.timestamp_ns,
        "city_T_ego": _pose_json(frame.city_T_ego),
        "cameras": [
            {
                "name": c.name,
                "jpeg_base64": base64.b64encode(c.jpeg).decode(),
                "intrinsics": {
                    "fx_px": c.intrinsics.fx_px,
                    "fy_px": c.intrinsics.fy_px,
                    "cx_px": c.intrinsics.cx_px,
                    "cy_px": c.intrinsics.cy_px,
                    "width_px": c.intrinsics.width_px,
                    "height_px": c.intrinsics.height_px,
                },
                "ego_T_cam": _pose_json(c.ego_T_cam),
            }
            for c in frame.cameras
        ],
    }
