"""Both REST apps' OpenAPI documents: every parameter described, the bearer scheme declared and used by the
operations that take a token, and one error body (`ErrorOut`) for every 4xx and 5xx; the answers match it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from priormap_maptile.metrics import Metrics as MapTileMetrics
from priormap_maptile.rest import create_app as create_maptile_app
from priormap_maptile.service import MapTileService
from priormap_maptile.settings import MapTileSettings
from priormap_maptile.store import MapStore

ERROR_REF = "#/components/schemas/ErrorOut"
TOKEN = "s3cret"
# Operations that take a token (when the service has one); every other operation is open to probes.
WITH_TOKEN = {
    "maptile": {
        ("get", "/v1/status"),
        ("get", "/v1/catalog"),
        ("get", "/v1/traversals/{traversal_id}"),
        ("delete", "/v1/traversals/{traversal_id}"),
        ("get", "/v1/coverage"),
        ("get", "/v1/changes"),
        ("get", "/v1/patch"),
        ("get", "/v1/tiles/{city}/{tx}/{ty}"),
        ("get", "/v1/tiles/{city}/{tx}/{ty}/bev.png"),
    },
    "perception": {("post", "/v1/perceive")},
}
# Not an error: readiness answers 503 with its own report until the model is loaded (what probes read).
NOT_ERRORS = {("perception", "get", "/readyz", "503")}


@pytest.fixture(scope="module")
def apps(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, FastAPI]]:
    from priormap_perception.serving.metrics import Metrics as PerceptionMetrics
    from priormap_perception.serving.rest import create_app as create_perception_app
    from priormap_perception.serving.settings import PerceptionSettings

    store = Path(tmp_path_factory.mktemp("openapi")) / "map.zarr"
    service = MapTileService(MapStore(str(store), descriptor_dim=8), cache_bytes=1 << 20)
    maptile_settings = MapTileSettings(read_token=TOKEN, write_token=TOKEN)
    # The documents and the refusals below never reach the model: a service without one is enough.
    perception = SimpleNamespace(settings=PerceptionSettings(token=TOKEN), metrics=PerceptionMetrics())
    try:
        yield {
            "maptile": create_maptile_app(service, maptile_settings, MapTileMetrics()),
            "perception": create_perception_app(perception, {}),  # type: ignore[arg-type]
        }
    finally:
        service.close()


def _operations(doc: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in doc["paths"].items():
        for method, operation in item.items():
            yield method, path, operation


@pytest.mark.parametrize("name", ["maptile", "perception"])
def test_every_parameter_has_a_description(apps: dict[str, FastAPI], name: str) -> None:
    doc = apps[name].openapi()
    undescribed = [
        (method, path, p["name"])
        for method, path, operation in _operations(doc)
        for p in operation.get("parameters", [])
        if not p.get("description", "").strip()
    ]
    assert not undescribed, undescribed
    assert any(op.get("parameters") for _, _, op in _operations(doc)) or name == "perception"


@pytest.mark.parametrize("name", ["maptile", "perception"])
def test_the_bearer_scheme_is_declared_and_used_where_a_token_is_taken(
    apps: dict[str, FastAPI], name: str
) -> None:
    doc = apps[name].openapi()
    schemes = doc["components"]["securitySchemes"]
    assert schemes == {
        "bearer": {"type": "http", "scheme": "bearer", "description": schemes["bearer"]["description"]}
    }
    secured = {(m, p) for m, p, op in _operations(doc) if op.get("security") == [{"bearer": []}]}
    assert secured == WITH_TOKEN[name]
    assert not [(m, p) for m, p, op in _operations(doc) if op.get("security") not in (None, [{"bearer": []}])]
    assert not [
        (m, p) for m, p, op in _operations(doc) for q in op.get("parameters", []) if q["in"] == "header"
    ]


@pytest.mark.parametrize("name", ["maptile", "perception"])
def test_every_error_response_is_the_one_error_body(apps: dict[str, FastAPI], name: str) -> None:
    doc = apps[name].openapi()
    other = []
    for method, path, operation in _operations(doc):
        assert "500" in operation["responses"], (method, path)
        for status, response in operation["responses"].items():
            if int(status) < 400 or (name, method, path, status) in NOT_ERRORS:
                continue
            schemas = {c.get("schema", {}).get("$ref") for c in response.get("content", {}).values()}
            if schemas != {ERROR_REF}:
                other.append((method, path, status, schemas))
    assert not other, other
    assert "HTTPValidationError" not in doc["components"]["schemas"]


def test_both_services_document_the_same_error_body(apps: dict[str, FastAPI]) -> None:
    maptile, perception = (apps[n].openapi()["components"]["schemas"] for n in ("maptile", "perception"))
    assert maptile["ErrorOut"] == perception["ErrorOut"]
    assert maptile["FieldIssue"] == perception["FieldIssue"]


def _is_error_body(body: dict[str, Any]) -> bool:
    return set(body) == {"error", "field", "message", "detail"}


def test_maptile_refusals_answer_with_the_error_body(apps: dict[str, FastAPI]) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(apps["maptile"]) as http:
        unknown = http.get("/v1/none-such", headers=auth)
        no_token = http.get("/v1/status")
        invalid = http.get(
            "/v1/patch", params={"city": "PIT", "tx_m": "x", "ty_m": 0, "range_m": 1}, headers=auth
        )
        missing = http.get("/v1/traversals/none-such", headers=auth)
    assert unknown.status_code == 404 and _is_error_body(unknown.json())
    assert no_token.status_code == 401 and no_token.json()["error"] == "PermissionDenied"
    assert invalid.status_code == 422 and invalid.json()["field"] == "tx_m", invalid.text
    assert [issue["loc"] for issue in invalid.json()["detail"]] == [["query", "tx_m"]]
    assert missing.status_code == 404 and missing.json()["error"] == "NotFound"
    assert all(_is_error_body(r.json()) for r in (no_token, invalid, missing))


def test_perception_refusals_answer_with_the_error_body(apps: dict[str, FastAPI]) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(apps["perception"]) as http:
        no_token = http.post("/v1/perceive", json={})
        invalid = http.post("/v1/perceive", json={"city": "PIT"}, headers=auth)
        not_allowed = http.get("/v1/perceive", headers=auth)
    assert no_token.status_code == 401 and no_token.json()["field"] == "authorization"
    assert invalid.status_code == 422 and invalid.json()["error"] == "InvalidArgument", invalid.text
    assert {".".join(map(str, issue["loc"])) for issue in invalid.json()["detail"]} >= {"body.timestamp_ns"}
    assert not_allowed.status_code == 405
    assert all(_is_error_body(r.json()) for r in (no_token, invalid, not_allowed))
