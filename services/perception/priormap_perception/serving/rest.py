"""REST transport of the perception service (FastAPI): health, readiness, metrics and `POST /v1/perceive`.

Two routers: the service's own state (health, readiness, metrics) and perception; the token of
`/v1/perceive` is the one bearer dependency of `priormap.rest`.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from priormap.errors import InvalidArgument
from priormap.rest import bearer_token, create_rest_app, error_response, error_responses
from priormap.v1 import common_pb2, perception_pb2
from priormap_perception.serving.rest_models import (
    BoxOut,
    HealthOut,
    PerceiveIn,
    PerceiveOut,
    PolylineOut,
    PoseIn,
    PriorOut,
    ReadyOut,
)
from priormap_perception.serving.service import Answer, PerceptionService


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
            refusal = error_response(413, "HTTPError", "request", f"body over {self.max_bytes} bytes")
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


def create_app(service: PerceptionService, ready: dict[str, Any]) -> FastAPI:
    """The FastAPI application; `ready["model"]` is set once the model is loaded and warmed up."""
    app = create_rest_app(
        "priormap perception service",
        "Camera 3D detection and vectorized mapping with a vision-only prior map.",
        on_error=lambda status: service.metrics.requests.labels("http", str(status)).inc(),
    )
    app.add_middleware(BodyLimit, max_bytes=service.settings.max_message_bytes)
    app.include_router(_service_router(service, ready))
    app.include_router(_perceive_router(service))
    return app


def _service_router(service: PerceptionService, ready: dict[str, Any]) -> APIRouter:
    """Liveness, readiness and the Prometheus metrics."""
    router = APIRouter(tags=["service"])

    @router.get("/healthz", response_model=HealthOut)
    async def healthz() -> HealthOut:
        """Liveness."""
        return HealthOut(status="ok")

    @router.get(
        "/readyz",
        response_model=ReadyOut,
        responses={503: {"model": ReadyOut, "description": "not ready yet: the model is loading"}},
    )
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

    @router.get("/metrics", response_class=PlainTextResponse)
    async def metrics() -> PlainTextResponse:
        """Prometheus text exposition."""
        return PlainTextResponse(service.metrics.render(), media_type="text/plain; version=0.0.4")

    return router


def _perceive_router(service: PerceptionService) -> APIRouter:
    """One frame in, boxes and polylines out."""
    router = APIRouter(tags=["perception"], responses=error_responses(400, 401, 413, 422, 429))
    token = bearer_token(service.settings.token.get_secret_value(), "inference")

    @router.post("/v1/perceive", response_model=PerceiveOut, dependencies=[token])
    async def perceive(body: PerceiveIn) -> PerceiveOut:
        """Boxes and polylines of one frame (no temporal state; use gRPC PerceiveStream for streams)."""
        answer = await service.perceive(await service.decode(request_from_json(body)))
        service.metrics.requests.labels("http", "200").inc()
        return _perceive_out(body, answer)

    return router


def _perceive_out(body: PerceiveIn, answer: Answer) -> PerceiveOut:
    """The JSON answer of one frame."""
    r, p = answer.result, answer.prior
    used = p.patch if p.patch is not None and p.used else None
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
            point_count=used.point_count if used is not None else 0,
            traversal_ids=sorted({pl.layer.traversal_id for pl in used.layers}) if used is not None else [],
        ),
        timing_ms={
            "prior": p.fetch_s * 1e3,
            "queue": answer.queue_s * 1e3,
            "model": answer.model_s * 1e3,
            "total": answer.total_s * 1e3,
        },
    )
