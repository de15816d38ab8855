"""What the services' REST apps share (FastAPI): the one error body, the bearer-token dependency, local docs.

Only the services import this module (it needs the `maptile` extra's FastAPI); a vehicle never does. The
token rule itself is `priormap.transport.require_bearer`, the same for every transport; this module only
hands it to FastAPI as a dependency, so that the OpenAPI document declares the bearer scheme.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from priormap.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PriormapError,
    ResourceExhausted,
)
from priormap.transport import require_bearer

# The HTTP status of each error class (an unknown class is a 500).
HTTP_STATUS: dict[type[PriormapError], int] = {
    InvalidArgument: 400,
    PermissionDenied: 401,
    NotFound: 404,
    FailedPrecondition: 409,
    ResourceExhausted: 429,
}
ERROR_DESCRIPTIONS: dict[int, str] = {
    400: "bad input, naming the field",
    401: "no valid token (when the service has one)",
    404: "the request names something that does not exist",
    409: "the service is not in a state to accept the request",
    413: "body over the service's message limit",
    422: "a field out of its documented type or range (each one listed in `detail`)",
    429: "over a limit of the moment; retry later",
    500: "an internal error",
}
# Swagger UI and ReDoc as packaged files, served by the app itself: no page asks a CDN for anything.
DOCS_ASSETS_URL = "/docs/assets"
_DOCS_PACKAGE = ("fastapi_offline", "static")

BEARER = HTTPBearer(
    scheme_name="bearer",
    auto_error=False,
    description="`Authorization: Bearer <token>`, needed only when the service was started with a token; "
    "each operation says which token it takes.",
)


class FieldIssue(BaseModel):
    """One field that failed validation: where and why (its value is not echoed)."""

    loc: list[str | int] = Field(description="where: the request part (body, query, ...) then the path")
    msg: str = Field(description="why, in words")
    type: str = Field(description="the kind of failure, e.g. `greater_than_equal`")


class ErrorOut(BaseModel):
    """Body of every 4xx and 5xx answer of both services: the error's kind, the field it names, and why."""

    error: str = Field(description="the error's kind, e.g. `InvalidArgument`, `PermissionDenied`, `NotFound`")
    field: str = Field(description="the request field at fault (`request` for the request as a whole)")
    message: str = Field(description="why, in words")
    detail: list[FieldIssue] = Field(
        default_factory=list, description="every field that failed validation (422 only; empty otherwise)"
    )


def error_response(
    status: int, kind: str, field: str, message: str, detail: list[FieldIssue] | None = None
) -> JSONResponse:
    """An answer with the one error body."""
    body = ErrorOut(error=kind, field=field, message=message, detail=detail or [])
    return JSONResponse(status_code=status, content=body.model_dump())


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` of these error statuses, each with the one error body."""
    return {s: {"model": ErrorOut, "description": ERROR_DESCRIPTIONS[s]} for s in statuses}


def bearer_token(token: str, role: str) -> Any:
    """A dependency that refuses a request without `Authorization: Bearer <token>` (when a token is set)."""

    async def check_token(
        request: Request, _: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]
    ) -> None:
        require_bearer(request.headers.get("authorization"), token, role)

    return Depends(check_token)


def create_rest_app(title: str, description: str, on_error: Callable[[int], None] | None = None) -> FastAPI:
    """A FastAPI app with the one error body for every refusal and its docs served from local files.

    `on_error` is called with the status of every error answer (for a service's request counter).
    """
    app = FastAPI(
        title=title,
        version="1",
        description=description,
        docs_url=None,
        redoc_url=None,
        responses=error_responses(500),
    )
    _install_error_handlers(app, on_error or (lambda _: None))
    _serve_docs_locally(app)
    return app


def _install_error_handlers(app: FastAPI, on_error: Callable[[int], None]) -> None:
    """Every refusal (the service's, the framework's, validation, a crash) answers with `ErrorOut`."""

    @app.exception_handler(PriormapError)
    async def _priormap_error(_: Request, exc: PriormapError) -> JSONResponse:
        status = next((code for kind, code in HTTP_STATUS.items() if isinstance(exc, kind)), 500)
        on_error(status)
        return error_response(status, type(exc).__name__, exc.field, exc.message)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        # The framework's own refusals: an unknown path, a method not allowed, a body it cannot take.
        on_error(exc.status_code)
        response = error_response(exc.status_code, "HTTPError", "request", str(exc.detail))
        response.headers.update(exc.headers or {})
        return response

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        on_error(422)
        issues = validation_issues(exc)
        first = issues[0] if issues else FieldIssue(loc=["request"], msg="invalid request", type="")
        return error_response(422, "InvalidArgument", _field_name(first.loc), first.msg, issues)

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception) -> JSONResponse:
        on_error(500)
        return error_response(500, "Internal", "request", "internal error (see the service log)")


def validation_issues(exc: RequestValidationError) -> list[FieldIssue]:
    """Where and why a request failed validation, without echoing its values.

    The default handler repeats each bad input, which fails to encode (a 500) when the input is text that
    JSON cannot carry, such as a lone surrogate.
    """
    return [
        FieldIssue(
            loc=[p if isinstance(p, int) else str(p) for p in error.get("loc", ())],
            msg=str(error.get("msg", "")),
            type=str(error.get("type", "")),
        )
        for error in exc.errors()
    ]


def _field_name(loc: list[str | int]) -> str:
    """The field as the caller named it: `body.cameras.0.name` → `cameras.0.name`, `query.k` → `k`."""
    parts = [str(p) for p in loc]
    return ".".join(parts[1:] if len(parts) > 1 else parts)


def _serve_docs_locally(app: FastAPI) -> None:
    """`/docs` (Swagger UI) and `/redoc` (ReDoc), their scripts and styles from the packaged copies."""
    app.mount(DOCS_ASSETS_URL, StaticFiles(packages=[_DOCS_PACKAGE]), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
            swagger_ui_parameters={"validatorUrl": None},  # no badge fetched from validator.swagger.io
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
            with_google_fonts=False,
        )
