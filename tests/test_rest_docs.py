"""`/docs` of both REST apps renders in headless Chromium with every request on loopback (air-gapped fleets).

Both services run as real processes on 127.0.0.1; Chromium is driven over the DevTools protocol on a pipe,
with every host name but 127.0.0.1 unresolvable. The page must show each operation of the app's OpenAPI
document, and every request the page made must have gone to the service itself.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import torch

from tests.support.browser import CHROMIUM, DevTools
from tests.support.procs import start_maptile, start_perception, stop_process

RENDER_TIMEOUT_S = 30.0
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"
)
# Paths Swagger UI has rendered, one per operation block.
RENDERED_PATHS_JS = "[...document.querySelectorAll('.opblock-summary-path')].map(e => e.dataset.path)"


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("docs")
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    maptile = start_maptile(root / "map.zarr", root / "logs", zenoh=False)
    try:
        perception = start_perception(checkpoint, maptile.grpc_target, root / "logs")
        try:
            yield {"maptile": maptile.http_base, "perception": perception.http_base}
        finally:
            stop_process(perception.proc)
    finally:
        stop_process(maptile.proc)


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[DevTools]:
    devtools = DevTools(tmp_path / "profile")
    try:
        yield devtools
    finally:
        devtools.close()


def _render_docs(browser: DevTools, url: str) -> list[str]:
    """Open `url` in a new page and wait until Swagger UI shows operations; returns their paths."""
    target = browser.call("Target.createTarget", url="about:blank")["targetId"]
    session = browser.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
    browser.call("Network.enable", session)
    browser.call("Page.navigate", session, url=url)
    deadline = time.monotonic() + RENDER_TIMEOUT_S
    paths: list[str] = []
    while not paths and time.monotonic() < deadline:
        time.sleep(0.2)
        result = browser.call("Runtime.evaluate", session, expression=RENDERED_PATHS_JS, returnByValue=True)
        paths = list(result["result"].get("value") or [])
    return paths


def _requested_urls(browser: DevTools) -> list[str]:
    return [
        e["params"]["request"]["url"] for e in browser.events if e["method"] == "Network.requestWillBeSent"
    ]


@pytest.mark.parametrize("name", ["maptile", "perception"])
def test_docs_render_every_operation_without_leaving_loopback(
    services: dict[str, str], browser: DevTools, name: str
) -> None:
    base = services[name]
    documented = set(httpx.get(f"{base}/openapi.json", timeout=10).json()["paths"])
    rendered = _render_docs(browser, f"{base}/docs")
    assert set(rendered) == documented, (rendered, documented)
    urls = _requested_urls(browser)
    assert f"{base}/openapi.json" in urls and any(u.endswith("/swagger-ui-bundle.js") for u in urls), urls
    assert [u for u in urls if not u.startswith(f"{base}/")] == []
