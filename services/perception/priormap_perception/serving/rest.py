"""REST transport of the perception service (FastAPI): health, readiness, metrics and `POST /v1/perceive`."""

from __future__ import annotations

import asyncio
import base64
import binascii
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Header
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import AfterValidator, BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from priormap.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PriormapError,
    ResourceExhausted,
)
from priormap.transport import bearer_matches
from priormap.v1 import common_pb2, perception_pb2
from priormap_perception.serving.service import PerceptionService

_HTTP: dict[type[PriormapError], int] = {
    InvalidArgument: 400,
    PermissionDenied: 401,
    NotFound: 404,
    FailedPrecondition: 409,
    ResourceExhausted: 429,
}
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


class ErrorOut(BaseModel):
    """A refused request: the error's kind, the field it names, and why."""

    error: str
    field: str
    message: str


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


def _error(status: int, kind: str, field: str, message: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"error": kind, "field": field, "message": message})


class BodyLimit:
    """ASGI middleware: a request body over `max_bytes` is answered 413 (JSON) before the app reads it.

    A declared `content-length` over the limit is refused at once; a body of unknown length is read up to
    the limit and refused when it goes over, so no request holds more than `max_bytes` in memory.
    (Starlette's own limit answers in plain text, which the OpenAPI document would not match.)
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass a request on with its body buffered, or refuse it with 413."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        too_long = declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes)
        body = None if too_long else await self._read(receive)
        if body is None:
            refusal = _error(413, "HTTPError", "request", f"body over {self.max_bytes} bytes")
            await refusal(scope, receive, send)
            return
        await self.app(scope, _replay(body, receive), send)

    async def _read(self, receive: Receive) -> bytes | None:
        """The whole body, or None as soon as it passes the limit."""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return b"".join(chunks)
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A `receive` that hands the buffered body over once, then passes on (e.g. the disconnect)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


def _validation_details(exc: RequestValidationError) -> list[dict[str, Any]]:
    """Where and why a body failed validation, without echoing its values.

    The default handler repeats each bad input, which fails to encode (a 500) when the input is text that
    JSON cannot carry, such as a lone surrogate.
    """
    return [
        {
            "loc": list(error.get("loc", ())),
            "msg": str(error.get("msg", "")),
            "type": str(error.get("type", "")),
        }
        for error in exc.errors()
    ]


def _pose(p: PoseIn) -> common_pb2.SE3:
    return common_pb2.SE3(rotation_row_major=p.rotation, translation_m=p.translation_m)


def request_from_json(body: PerceiveIn) -> perception_pb2.PerceiveRequest:
    """The same request message the gRPC transport receives."""
    cameras = []
    for camera in body.cameras:
        try:
            jpeg = base64.b64decode(camera.jpeg_base64, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise InvalidArgument(f"cameras[{camera.name}].jpeg_base64", "not valid base64") from exc
        k = camera.intrinsics
        cameras.append(
            perception_pb2.CameraImage(
                name=camera.name,
                jpeg=jpeg,
                ego_T_cam=_pose(camera.ego_T_cam),
                intrinsics=perception_pb2.PinholeIntrinsics(
                    fx_px=k.fx_px,
                    fy_px=k.fy_px,
                    cx_px=k.cx_px,
                    cy_px=k.cy_px,
                    width_px=k.width_px,
                    height_px=k.height_px,
                ),
            )
        )
    return perception_pb2.PerceiveRequest(
        vehicle_id=body.vehicle_id,
        log_id=body.log_id,
        city=body.city,
        timestamp_ns=body.timestamp_ns,
        city_T_ego=_pose(body.city_T_ego),
        cameras=cameras,
        score_threshold=body.score_threshold,
        prior_mode=perception_pb2.PRIOR_MODE_OFF if body.prior == "off" else perception_pb2.PRIOR_MODE_AUTO,
    )


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "bad input, naming the field"},
    401: {"model": ErrorOut, "description": "no valid token (when the service has one)"},
    413: {"model": ErrorOut, "description": "body over max_message_bytes"},
    429: {"model": ErrorOut, "description": "over a limit of the moment"},
}


def create_app(service: PerceptionService, ready: dict[str, Any]) -> FastAPI:
    """The FastAPI application; `ready["model"]` is set once the model is loaded and warmed up."""
    app = FastAPI(
        title="priormap perception service",
        version="1",
        description="Camera 3D detection and vectorized mapping with a vision-only prior map.",
    )
    app.add_middleware(BodyLimit, max_bytes=service.settings.max_message_bytes)
    token = service.settings.token.get_secret_value()

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Any, exc: StarletteHTTPException) -> JSONResponse:
        # The framework's own refusals (a body it cannot parse, over max_body_size, an unknown path) take
        # the same JSON shape as the service's errors.
        service.metrics.requests.labels("http", str(exc.status_code)).inc()
        response = _error(exc.status_code, "HTTPError", "request", str(exc.detail))
        response.headers.update(exc.headers or {})
        return response

    @app.exception_handler(RequestValidationError)
    async def _invalid_body(_: Any, exc: RequestValidationError) -> JSONResponse:
        service.metrics.requests.labels("http", "422").inc()
        return JSONResponse(status_code=422, content={"detail": _validation_details(exc)})

    @app.exception_handler(PriormapError)
    async def _priormap_error(_: Any, exc: PriormapError) -> JSONResponse:
        status = next((code for kind, code in _HTTP.items() if isinstance(exc, kind)), 500)
        service.metrics.requests.labels("http", str(status)).inc()
        return _error(status, type(exc).__name__, exc.field, exc.message)

    @app.get("/healthz", response_model=HealthOut)
    async def healthz() -> HealthOut:
        """Liveness."""
        return HealthOut(status="ok")

    @app.get("/readyz", response_model=ReadyOut, responses={503: {"model": ReadyOut}})
    async def readyz() -> JSONResponse:
        """Ready when the model is loaded; reports whether the map-tile service answers (degraded if not)."""
        maptile = await asyncio.to_thread(service.priors.probe) if service.priors is not None else False
        body = {
            "model_loaded": bool(ready.get("model")),
            "maptile_reachable": maptile,
            "mode": "prior" if maptile and service.runner.uses_prior else "camera-only",
            "device": str(service.runner.device),
            "config": service.runner.config.name,
        }
        return JSONResponse(status_code=200 if body["model_loaded"] else 503, content=body)

    @app.get("/metrics", response_class=PlainTextResponse)
    async def metrics() -> PlainTextResponse:
        """Prometheus text exposition."""
        return PlainTextResponse(service.metrics.render(), media_type="text/plain; version=0.0.4")

    @app.post("/v1/perceive", response_model=PerceiveOut, responses=ERROR_RESPONSES)
    async def perceive(
        body: PerceiveIn, authorization: Annotated[str | None, Header()] = None
    ) -> PerceiveOut:
        """Boxes and polylines of one frame (no temporal state; use gRPC PerceiveStream for streams)."""
        if token and not bearer_matches(authorization, token):
            raise PermissionDenied("authorization", "a valid token is required")
        answer = await service.perceive(await service.decode(request_from_json(body)))
        r, p = answer.result, answer.prior
        service.metrics.requests.labels("http", "200").inc()
        return PerceiveOut(
            vehicle_id=body.vehicle_id,
            timestamp_ns=body.timestamp_ns,
            boxes=[
                BoxOut(
                    category=c,
                    score=float(s),
                    center_m=ce.tolist(),
                    size_lwh_m=sz.tolist(),
                    yaw_rad=float(y),
                    velocity_mps=v.tolist(),
                )
                for c, s, ce, sz, y, v in zip(
                    r.category, r.score, r.center_m, r.size_lwh_m, r.yaw_rad, r.velocity_mps, strict=True
                )
            ],
            polylines=[
                PolylineOut(label=lab, score=float(s), points_m=pts.tolist())
                for lab, s, pts in zip(r.polyline_label, r.polyline_score, r.polylines_m, strict=True)
            ],
            prior=PriorOut(
                used=p.used,
                status=p.status,
                detail=p.detail,
                point_count=p.patch.point_count if p.patch is not None and p.used else 0,
                traversal_ids=sorted({pl.layer.traversal_id for pl in p.patch.layers})
                if p.patch is not None and p.used
                else [],
            ),
            timing_ms={
                "prior": p.fetch_s * 1e3,
                "queue": answer.queue_s * 1e3,
                "model": answer.model_s * 1e3,
                "total": answer.total_s * 1e3,
            },
        )

    return app
