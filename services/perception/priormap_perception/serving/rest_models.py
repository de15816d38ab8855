"""Bodies of the perception service's REST transport (as its OpenAPI document shows)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, Field

INT64_MAX = 2**63 - 1
JPEG_MAX_SIDE_PX = 65_535  # the largest side a JPEG header can declare
MAX_CAMERAS = 16
MAX_TEXT_CHARS = 256


def _wire_text(value: str) -> str:
    """Text that a protobuf string can carry (UTF-8: no lone surrogates, which JSON escapes allow)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError("is not valid UTF-8 (a lone surrogate)") from exc
    return value


WireText = Annotated[str, Field(max_length=MAX_TEXT_CHARS), AfterValidator(_wire_text)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class PoseIn(BaseModel):
    """A rigid transform dst_T_src: rotation (row-major 3x3) and translation in metres."""

    rotation: list[Finite] = Field(min_length=9, max_length=9)
    translation_m: list[Finite] = Field(min_length=3, max_length=3)


class IntrinsicsIn(BaseModel):
    """Pinhole intrinsics of the image as sent."""

    fx_px: Finite
    fy_px: Finite
    cx_px: Finite
    cy_px: Finite
    width_px: int = Field(ge=1, le=JPEG_MAX_SIDE_PX)
    height_px: int = Field(ge=1, le=JPEG_MAX_SIDE_PX)


class CameraIn(BaseModel):
    """One ring camera's JPEG (base64) and calibration."""

    name: WireText
    jpeg_base64: str
    intrinsics: IntrinsicsIn
    ego_T_cam: PoseIn


class PerceiveIn(BaseModel):
    """One multi-camera frame."""

    vehicle_id: WireText = ""
    log_id: WireText = ""
    city: WireText
    timestamp_ns: int = Field(ge=1, le=INT64_MAX)
    city_T_ego: PoseIn
    cameras: list[CameraIn] = Field(max_length=MAX_CAMERAS)
    prior: Literal["auto", "off"] = "auto"
    score_threshold: float = Field(0.0, ge=0, le=1)


class BoxOut(BaseModel):
    """A 3D box in the ego frame."""

    category: str
    score: float
    center_m: list[float]
    size_lwh_m: list[float]
    yaw_rad: float
    velocity_mps: list[float]


class PolylineOut(BaseModel):
    """A map element in the ego frame."""

    label: str
    score: float
    points_m: list[list[float]]


class PriorOut(BaseModel):
    """Which prior the frame used."""

    used: bool
    status: str
    detail: str
    point_count: int
    traversal_ids: list[str]


class PerceiveOut(BaseModel):
    """Outputs of one frame."""

    vehicle_id: str
    timestamp_ns: int
    boxes: list[BoxOut]
    polylines: list[PolylineOut]
    prior: PriorOut
    timing_ms: dict[str, float]


class HealthOut(BaseModel):
    """Liveness."""

    status: Literal["ok"]


class ReadyOut(BaseModel):
    """Readiness: 200 once the model is loaded, 503 before."""

    model_loaded: bool
    maptile_reachable: bool
    mode: Literal["prior", "camera-only"]
    device: str
    config: str
