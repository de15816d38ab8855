"""REST transport of the map-tile service (FastAPI): health, metrics, catalog, coverage, patch download."""

from __future__ import annotations

import asyncio
import io
import time
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel

from priormap.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PriormapError,
    ResourceExhausted,
)
from priormap.geometry import SE3
from priormap.mapformat import TraversalManifest
from priormap.retrieval import PATCH_COLUMNS
from priormap.transport import require_bearer
from priormap_maptile.metrics import Metrics
from priormap_maptile.service import MapTileService
from priormap_maptile.settings import MapTileSettings

NPZ_MEDIA_TYPE = "application/x-npz"
PROMETHEUS_MEDIA_TYPE = "text/plain; version=0.0.4"

_HTTP_STATUS: dict[type[PriormapError], int] = {
    InvalidArgument: 400,
    PermissionDenied: 401,
    NotFound: 404,
    FailedPrecondition: 409,
    ResourceExhausted: 429,
}


class TileOut(BaseModel):
    """A tile key."""

    city: str
    tx: int
    ty: int


class TraversalOut(BaseModel):
    """A catalog entry."""

    traversal_id: str
    log_id: str
    city: str
    start_time_ns: int
    end_time_ns: int
    status: str
    point_count: int
    layer_count: int
    tiles: list[TileOut]
    feature_backend: str
    reconstruction_backend: str
    builder_version: str
    pca_basis_version: str
    committed_time_ns: int
    version: str


class CoverageOut(BaseModel):
    """Traversals covering a tile."""

    city: str
    tx: int
    ty: int
    traversal_count: int
    point_count: int
    version: str


class HealthOut(BaseModel):
    """Liveness."""

    status: str


class StatusOut(BaseModel):
    """What the service holds and does now."""

    status: str
    traversals: int
    layers: int
    cities: list[str]
    descriptor_dim: int
    uploads_in_progress: int
    upload_buffer_bytes: int


class ErrorOut(BaseModel):
    """Body of every 4xx answer."""

    error: str
    field: str
    message: str


def _traversal_out(m: TraversalManifest) -> TraversalOut:
    return TraversalOut(
        traversal_id=m.meta.traversal_id,
        log_id=m.meta.log_id,
        city=m.meta.city,
        start_time_ns=m.meta.start_time_ns,
        end_time_ns=m.meta.end_time_ns,
        status=m.status,
        point_count=m.point_count,
        layer_count=len(m.layers),
        tiles=[TileOut(city=t.city, tx=t.tx, ty=t.ty) for t in m.tiles],
        feature_backend=m.meta.feature_backend,
        reconstruction_backend=m.meta.reconstruction_backend,
        builder_version=m.meta.builder_version,
        pca_basis_version=m.meta.pca_basis_version,
        committed_time_ns=m.committed_time_ns,
        version=m.version,
    )


def create_app(service: MapTileService, settings: MapTileSettings, metrics: Metrics) -> FastAPI:
    """The FastAPI application over one service object."""
    app = FastAPI(
        title="priormap map-tile service",
        version="1",
        description="Tiled vision-only prior map: catalog, coverage and patch retrieval.",
        responses={400: {"model": ErrorOut}, 401: {"model": ErrorOut}, 404: {"model": ErrorOut}},
    )
    write_token = settings.write_token.get_secret_value()
    read_token = settings.read_token.get_secret_value()

    def authorize(authorization: str | None, write: bool) -> None:
        require_bearer(authorization, write_token if write else read_token, "write" if write else "read")

    @app.middleware("http")
    async def _count(request: Request, call_next: Any) -> Response:
        start = time.perf_counter()
        response: Response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.requests.labels("http", path, str(response.status_code)).inc()
        metrics.latency.labels("http", path).observe(time.perf_counter() - start)
        return response

    @app.exception_handler(PriormapError)
    async def _priormap_error(request: Request, exc: PriormapError) -> JSONResponse:
        status = next((code for kind, code in _HTTP_STATUS.items() if isinstance(exc, kind)), 500)
        return JSONResponse(
            status_code=status,
            content={"error": type(exc).__name__, "field": exc.field, "message": exc.message},
        )

    @app.get("/healthz", response_model=HealthOut)
    async def healthz() -> HealthOut:
        """Liveness, open to probes: says nothing about the map (that is `/v1/status`)."""
        return HealthOut(status="ok")

    @app.get("/v1/status", response_model=StatusOut)
    async def status(authorization: Annotated[str | None, Header()] = None) -> StatusOut:
        """What the service holds and does now (requires the read token when one is set)."""
        authorize(authorization, write=False)
        uploads, upload_bytes = service.upload_stats()
        return StatusOut(
            status="ok",
            traversals=len(service.list_traversals()),
            layers=service.layer_count(),
            cities=service.cities_served(),
            descriptor_dim=service.descriptor_dim,
            uploads_in_progress=uploads,
            upload_buffer_bytes=upload_bytes,
        )

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {PROMETHEUS_MEDIA_TYPE: {}}, "description": "Prometheus text format"}},
    )
    async def prometheus_metrics() -> Response:
        """Prometheus text exposition (open to scrapers; catalog sizes only when reads are open)."""
        metrics.cache_bytes.set(service.cache.nbytes)
        metrics.cache_hits.set(service.cache.hits)
        metrics.cache_misses.set(service.cache.misses)
        if not read_token:
            metrics.traversals.set(len(service.list_traversals()))
            metrics.layers.set(service.layer_count())
        uploads, upload_bytes = service.upload_stats()
        metrics.open_uploads.set(uploads)
        metrics.upload_bytes.set(upload_bytes)
        return Response(metrics.render(with_catalog=not read_token), media_type=PROMETHEUS_MEDIA_TYPE)

    @app.get("/v1/catalog", response_model=list[TraversalOut])
    async def catalog(
        city: str = "", authorization: Annotated[str | None, Header()] = None
    ) -> list[TraversalOut]:
        """Every committed traversal (optionally of one city)."""
        authorize(authorization, write=False)
        manifests = await asyncio.to_thread(service.list_traversals, city)
        return [_traversal_out(m) for m in manifests]

    @app.get("/v1/traversals/{traversal_id}", response_model=TraversalOut)
    async def traversal(
        traversal_id: str, authorization: Annotated[str | None, Header()] = None
    ) -> TraversalOut:
        """One catalog entry."""
        authorize(authorization, write=False)
        return _traversal_out(service.get_traversal(traversal_id))

    @app.delete("/v1/traversals/{traversal_id}")
    async def delete_traversal(
        traversal_id: str, authorization: Annotated[str | None, Header()] = None
    ) -> dict[str, Any]:
        """Remove a traversal from the map (requires the write token when one is set)."""
        authorize(authorization, write=True)
        tiles = await asyncio.to_thread(service.delete_traversal, traversal_id)
        return {"deleted": traversal_id, "tiles": [{"city": t.city, "tx": t.tx, "ty": t.ty} for t in tiles]}

    @app.get("/v1/coverage", response_model=list[CoverageOut])
    async def coverage(city: str, authorization: Annotated[str | None, Header()] = None) -> list[CoverageOut]:
        """How many traversals cover each tile of a city."""
        authorize(authorization, write=False)
        return [
            CoverageOut(
                city=r.key.city,
                tx=r.key.tx,
                ty=r.key.ty,
                traversal_count=r.traversal_count,
                point_count=r.point_count,
                version=r.version,
            )
            for r in await asyncio.to_thread(service.coverage, city)
        ]

    @app.get(
        "/v1/patch",
        response_class=Response,
        responses={
            200: {
                "content": {NPZ_MEDIA_TYPE: {}},
                "description": "numpy .npz with the requested columns (default xyz_ego, confidence, rgb, "
                "descriptor), layer_rows, layer_traversal_ids, layer_covered_traversal_ids",
            }
        },
    )
    async def patch(
        city: str,
        tx_m: float,
        ty_m: float,
        range_m: float,
        tz_m: float = 0.0,
        qw: float = 1.0,
        qx: float = 0.0,
        qy: float = 0.0,
        qz: float = 0.0,
        query_time_ns: int = 0,
        current_log_id: str = "",
        exclude_window_s: float | None = None,
        exclude: Annotated[list[str] | None, Query()] = None,
        layer_policy: str = "all",
        k: int = 0,
        merge_voxel_m: float = 0.0,
        columns: str = ",".join(PATCH_COLUMNS),
        authorization: Annotated[str | None, Header()] = None,
    ) -> Response:
        """Prior points around `city_T_ego` (AV2 convention: quaternion qw qx qy qz, translation) as .npz."""
        authorize(authorization, write=False)
        pose = SE3.from_quaternion(qw, qx, qy, qz, np.array([tx_m, ty_m, tz_m]), "city_T_ego")
        query = service.make_query(
            city=city,
            city_T_ego=pose,
            range_m=range_m,
            query_time_ns=query_time_ns,
            current_log_id=current_log_id,
            exclude_window_s=settings.exclude_window_s if exclude_window_s is None else exclude_window_s,
            exclude_traversal_ids=frozenset(exclude or ()),
            layer_policy=layer_policy,
            k=k,
            merge_voxel_m=merge_voxel_m,
            columns=tuple(c for c in columns.split(",") if c),
        )
        result = await asyncio.to_thread(service.get_patch, query)
        buffer = io.BytesIO()
        layer_rows = np.array(
            [[pl.row_offset, pl.point_count] for pl in result.layers], dtype=np.int64
        ).reshape(-1, 2)
        layer_ids = np.array([pl.layer.traversal_id for pl in result.layers], dtype=np.str_)
        # A merged layer (tile compaction) has no traversal of its own: the ones it covers, comma-separated.
        covers = np.array([",".join(pl.layer.covers) for pl in result.layers], dtype=np.str_)
        np.savez(
            buffer,
            allow_pickle=False,
            **result.columns,
            layer_rows=layer_rows,
            layer_traversal_ids=layer_ids,
            layer_covered_traversal_ids=covers,
        )
        return Response(
            buffer.getvalue(),
            media_type=NPZ_MEDIA_TYPE,
            headers={
                "X-Priormap-Point-Count": str(result.point_count),
                "X-Priormap-Excluded": ",".join(result.excluded_traversal_ids),
            },
        )

    return app
