"""`/docs` of both REST apps renders in headless Chromium with every request on loopback (air-gapped fleets).

Both services run as real processes on 127.0.0.1; Chromium is driven over the DevTools protocol on a pipe,
with every host name but 127.0.0.1 unresolvable. The page must show each operation of the app's OpenAPI
document, and every request the page made must have gone to the service itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch

from tests.support.procs import start_maptile, start_perception, stop_process

CHROMIUM = shutil.which("chromium")
RENDER_TIMEOUT_S = 30.0
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"
)
# Paths Swagger UI has rendered, one per operation block.
RENDERED_PATHS_JS = "[...document.querySelectorAll('.opblock-summary-path')].map(e => e.dataset.path)"


class DevTools:
    """A headless Chromium driven over `--remote-debugging-pipe` (NUL-separated JSON on fds 3 and 4)."""

    def __init__(self, profile: Path) -> None:
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        args = [
            str(CHROMIUM),
            "--headless",
            "--remote-debugging-pipe",
            f"--user-data-dir={profile}",
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-gpu",
            "about:blank",
        ]
        if os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to sandbox as root

        # The browser reads commands on fd 3 and writes answers on fd 4: bash puts the pipes there (dash
        # takes no file descriptor over 9, and pytest's capture holds the low ones).
        on_3_and_4 = f'exec "$0" "$@" 3<&{to_browser_r} 4>&{from_browser_w}'
        self.proc = subprocess.Popen(
            ["bash", "-c", on_3_and_4, *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            pass_fds=(to_browser_r, from_browser_w),
        )
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._next_id = 0
        self._replies: dict[int, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self._inbox: queue.Queue[dict[str, Any] | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        buffer = b""
        while chunk := os.read(self._from_browser, 1 << 16):
            buffer += chunk
            *messages, buffer = buffer.split(b"\0")
            for message in messages:
                self._inbox.put(json.loads(message))
        self._inbox.put(None)

    def call(self, method: str, session: str = "", timeout_s: float = 10.0, **params: Any) -> dict[str, Any]:
        """Send one command and wait for its answer (events that arrive meanwhile are kept)."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while self._next_id not in self._replies:
            self._receive(deadline)
        reply = self._replies.pop(self._next_id)
        assert "error" not in reply, (method, reply["error"])
        return dict(reply.get("result", {}))

    def _receive(self, deadline: float) -> None:
        message = self._inbox.get(timeout=max(0.0, deadline - time.monotonic()))
        if message is None:
            raise RuntimeError("chromium closed its pipe")
        if "id" in message:
            self._replies[message["id"]] = message
        else:
            self.events.append(message)

    def close(self) -> None:
        """Ask the browser to quit, then make sure it has."""
        with contextlib.suppress(AssertionError, RuntimeError, queue.Empty, OSError):
            self.call("Browser.close", timeout_s=5)
        stop_process(self.proc)
        os.close(self._to_browser)
        os.close(self._from_browser)


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    from priormap_perception.model.config import preset
    from priormap_perception.model.model import PerceptionModel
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
