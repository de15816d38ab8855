"""REST transport of the map-tile service (FastAPI): one router per resource over `MapTileService`.

Service (health, status, metrics), catalog (traversals, coverage, changes) and patch; each operation that
needs a token says so with the one bearer dependency of `priormap.rest`.
"""

from __future__ import annotations

import asyncio
import io
import time
from pathlib import Path as FilePath
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, FastAPI, Path, Query, Request
from fastapi.responses import HTMLResponse, Response

from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap.rest import bearer_token, create_rest_app, error_responses
from priormap.retrieval import Patch, PatchQuery
from priormap_maptile.bev_image import render_tile
from priormap_maptile.metrics import Metrics
from priormap_maptile.rest_models import (
    ChangeOut,
    CoverageOut,
    DeletedOut,
    HealthOut,
    PatchParams,
    StatusOut,
    TileDetailOut,
    TileOut,
    TraversalOut,
)
from priormap_maptile.service import MapTileService
from priormap_maptile.settings import MapTileSettings

NPZ_MEDIA_TYPE = "application/x-npz"
PROMETHEUS_MEDIA_TYPE = "text/plain; version=0.0.4"

TraversalId = Annotated[str, Path(description="id of a committed traversal")]
MAX_LISTED_CELLS = 10_000  # a tile has 100 x 100 cells


def create_app(service: MapTileService, settings: MapTileSettings, metrics: Metrics) -> FastAPI:
    """The FastAPI application over one service object."""
    app = create_rest_app(
        "priormap map-tile service", "Tiled vision-only prior map: catalog, coverage and patch retrieval."
    )
    read = bearer_token(settings.read_token.get_secret_value(), "read")
    write = bearer_token(settings.write_token.get_secret_value(), "write")
    app.include_router(_service_router(service, metrics, read, open_reads=not settings.read_token))
    app.include_router(_catalog_router(service, read, write))
    app.include_router(_patch_router(service, read))
    app.include_router(_tiles_router(service, read))
    app.include_router(_viewer_router())
    _count_requests(app, metrics)
    return app


def _count_requests(app: FastAPI, metrics: Metrics) -> None:
    """Every answer counted and timed by route and status."""

    @app.middleware("http")
    async def _count(request: Request, call_next: Any) -> Response:
        start = time.perf_counter()
        response: Response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.requests.labels("http", path, str(response.status_code)).inc()
        metrics.latency.labels("http", path).observe(time.perf_counter() - start)
        return response


def _service_router(service: MapTileService, metrics: Metrics, read: Any, open_reads: bool) -> APIRouter:
    """Liveness, the service's state and its Prometheus metrics."""
    router = APIRouter(tags=["service"])

    @router.get("/healthz", response_model=HealthOut)
    async def healthz() -> HealthOut:
        """Liveness, open to probes: says nothing about the map (that is `/v1/status`)."""
        return HealthOut(status="ok")

    @router.get("/v1/status", response_model=StatusOut, dependencies=[read], responses=error_responses(401))
    async def status() -> StatusOut:
        """What the service holds and does now (requires the read token when one is set)."""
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

    @router.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {PROMETHEUS_MEDIA_TYPE: {}}, "description": "Prometheus text format"}},
    )
    async def prometheus_metrics() -> Response:
        """Prometheus text exposition (open to scrapers; catalog sizes only when reads are open)."""
        metrics.cache_bytes.set(service.cache.nbytes)
        metrics.cache_hits.set(service.cache.hits)
        metrics.cache_misses.set(service.cache.misses)
        if open_reads:
            metrics.traversals.set(len(service.list_traversals()))
            metrics.layers.set(service.layer_count())
        uploads, upload_bytes = service.upload_stats()
        metrics.open_uploads.set(uploads)
        metrics.upload_bytes.set(upload_bytes)
        return Response(metrics.render(with_catalog=open_reads), media_type=PROMETHEUS_MEDIA_TYPE)

    return router


def _catalog_router(service: MapTileService, read: Any, write: Any) -> APIRouter:
    """The committed traversals and how they cover the tiles."""
    router = APIRouter(tags=["catalog"], responses=error_responses(400, 401, 404, 422))

    @router.get("/v1/catalog", response_model=list[TraversalOut], dependencies=[read])
    async def catalog(
        city: Annotated[str, Query(description="only this city's traversals; empty for all")] = "",
    ) -> list[TraversalOut]:
        """Every committed traversal (optionally of one city)."""
        manifests = await asyncio.to_thread(service.list_traversals, city)
        return [TraversalOut.of(m) for m in manifests]

    @router.get("/v1/traversals/{traversal_id}", response_model=TraversalOut, dependencies=[read])
    async def traversal(traversal_id: TraversalId) -> TraversalOut:
        """One catalog entry."""
        return TraversalOut.of(service.get_traversal(traversal_id))

    @router.delete(
        "/v1/traversals/{traversal_id}",
        response_model=DeletedOut,
        dependencies=[write],
        responses=error_responses(409),
    )
    async def delete_traversal(traversal_id: TraversalId) -> DeletedOut:
        """Remove a traversal from the map (requires the write token when one is set)."""
        tiles = await asyncio.to_thread(service.delete_traversal, traversal_id)
        return DeletedOut(deleted=traversal_id, tiles=[TileOut(city=t.city, tx=t.tx, ty=t.ty) for t in tiles])

    @router.get("/v1/coverage", response_model=list[CoverageOut], dependencies=[read])
    async def coverage(city: Annotated[str, Query(description="city code, e.g. `PIT`")]) -> list[CoverageOut]:
        """How many traversals cover each tile of a city."""
        return [
            CoverageOut(
                city=r.key.city,
                tx=r.key.tx,
                ty=r.key.ty,
                traversal_count=r.traversal_count,
                point_count=r.point_count,
                version=r.version,
                change_score=r.change_score,
                last_changed_ns=r.last_changed_ns,
            )
            for r in await asyncio.to_thread(service.coverage, city)
        ]

    @router.get("/v1/changes", response_model=list[ChangeOut], dependencies=[read])
    async def changes(
        city: Annotated[str, Query(description="city code, e.g. `PIT`")],
        since: Annotated[int, Query(ge=0, description="only changes observed at or after, ns")] = 0,
        min_score: Annotated[float, Query(ge=0, le=1, description="only tiles changed this much")] = 0.0,
        max_cells: Annotated[int, Query(ge=0, le=MAX_LISTED_CELLS, description="cells per item")] = 1000,
        confirmed: Annotated[
            bool,
            Query(
                description="only the cells a later traversal confirmed, by confirmation time (`since` "
                "then counts from it; changes with none left out)"
            ),
        ] = False,
    ) -> list[ChangeOut]:
        """The map changes committed traversals found, per tile, oldest first."""
        if confirmed:
            parts = await asyncio.to_thread(service.confirmed_changes, city, since, min_score)
            return [ChangeOut.confirmed(part, max_cells) for part in parts]
        found = await asyncio.to_thread(service.changes, city, since, min_score)
        return [ChangeOut.of(doc, change, max_cells) for doc, change in found]

    return router


def _patch_router(service: MapTileService, read: Any) -> APIRouter:
    """Prior points around a pose, as one numpy `.npz` download."""
    router = APIRouter(tags=["patch"], responses=error_responses(400, 401, 404, 422, 429))

    @router.get(
        "/v1/patch",
        response_class=Response,
        dependencies=[read],
        responses={
            200: {
                "content": {NPZ_MEDIA_TYPE: {}},
                "description": "numpy .npz with the requested columns (default xyz_ego, confidence, rgb, "
                "descriptor), layer_rows, layer_traversal_ids, layer_covered_traversal_ids",
            }
        },
    )
    async def patch(params: Annotated[PatchParams, Query()]) -> Response:
        """Prior points around `city_T_ego` (AV2 convention: quaternion qw qx qy qz, translation) as .npz."""
        result = await asyncio.to_thread(service.get_patch, _patch_query(service, params))
        return Response(
            _npz(result),
            media_type=NPZ_MEDIA_TYPE,
            headers={
                "X-Priormap-Point-Count": str(result.point_count),
                "X-Priormap-Excluded": ",".join(result.excluded_traversal_ids),
            },
        )

    return router


TILE_INDEX_LIMIT = 1 << 31
City = Annotated[str, Path(description="city code, e.g. `PIT`")]
TileX = Annotated[
    int, Path(description="tile column: floor(x / 50 m)", ge=-TILE_INDEX_LIMIT, lt=TILE_INDEX_LIMIT)
]
TileY = Annotated[
    int, Path(description="tile row: floor(y / 50 m)", ge=-TILE_INDEX_LIMIT, lt=TILE_INDEX_LIMIT)
]


def _tiles_router(service: MapTileService, read: Any) -> APIRouter:
    """One tile at a time, as the coverage viewer shows it: its traversals and a picture of its prior."""
    router = APIRouter(tags=["tiles"], responses=error_responses(400, 401, 404, 422))

    @router.get("/v1/tiles/{city}/{tx}/{ty}", response_model=TileDetailOut, dependencies=[read])
    async def tile(city: City, tx: TileX, ty: TileY) -> TileDetailOut:
        """A tile's traversals (id, time span, points), version, freshness and merged layer."""
        return TileDetailOut.of(await asyncio.to_thread(service.tile_detail, TileKey(city, tx, ty)))

    @router.get(
        "/v1/tiles/{city}/{tx}/{ty}/bev.png",
        response_class=Response,
        dependencies=[read],
        responses={200: {"content": {"image/png": {}}, "description": "the tile from above, north up"}},
    )
    async def tile_picture(
        city: City,
        tx: TileX,
        ty: TileY,
        color: Annotated[
            Literal["height", "rgb", "descriptor"], Query(description="what colours a point")
        ] = "height",
        size: Annotated[
            int, Query(ge=16, le=1024, description="edge of the square picture, in pixels")
        ] = 256,
    ) -> Response:
        """The tile's prior seen from above (its merged layer where compacted), coloured as asked."""
        key = TileKey(city, tx, ty)
        await asyncio.to_thread(service.tile_detail, key)  # NotFound for a tile without layers
        columns = ("xyz_ego",) + (
            ("rgb",) if color == "rgb" else ("descriptor",) if color == "descriptor" else ()
        )
        patch = await asyncio.to_thread(service.tile_patch, key, columns)
        image = await asyncio.to_thread(render_tile, patch.columns, color, size)
        return Response(image, media_type="image/png")

    return router


VIEWER_DIR = FilePath(__file__).with_name("viewer")
VIEWER_ASSETS = {"viewer.js": "text/javascript", "viewer.css": "text/css"}


def _viewer_router() -> APIRouter:
    """The coverage viewer: one page and its two assets, all from the package (no CDN)."""
    router = APIRouter(include_in_schema=False)

    @router.get("/map", response_class=HTMLResponse)
    async def viewer() -> HTMLResponse:
        return HTMLResponse((VIEWER_DIR / "index.html").read_text())

    @router.get("/map/{asset}")
    async def viewer_asset(asset: str) -> Response:
        media = VIEWER_ASSETS.get(asset)
        if media is None:
            return Response(status_code=404)
        return Response((VIEWER_DIR / asset).read_bytes(), media_type=media)

    return router


def _patch_query(service: MapTileService, p: PatchParams) -> PatchQuery:
    """The service's query of the request (its defaults where the request leaves a value out)."""
    pose = SE3.from_quaternion(p.qw, p.qx, p.qy, p.qz, np.array([p.tx_m, p.ty_m, p.tz_m]), "city_T_ego")
    window = {} if p.exclude_window_s is None else {"exclude_window_s": p.exclude_window_s}
    return service.make_query(
        city=p.city,
        city_T_ego=pose,
        range_m=p.range_m,
        query_time_ns=p.query_time_ns,
        current_log_id=p.current_log_id,
        exclude_traversal_ids=frozenset(p.exclude or ()),
        layer_policy=p.layer_policy,
        k=p.k,
        merge_voxel_m=p.merge_voxel_m,
        columns=tuple(c for c in p.columns.split(",") if c),
        keep_contradicted=p.keep_contradicted,
        **window,
    )


def _npz(result: Patch) -> bytes:
    """The patch's columns and per-layer rows and ids as one `.npz` file."""
    buffer = io.BytesIO()
    layer_rows = np.array([[pl.row_offset, pl.point_count] for pl in result.layers], dtype=np.int64).reshape(
        -1, 2
    )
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
    return buffer.getvalue()
