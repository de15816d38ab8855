"""The coverage viewer (`GET /map`) and the tile endpoints it reads, on a real map-tile process with a read
token: the API answers and refuses as it should, and headless Chromium renders the tiles, a click's
traversals and the tile's picture, every request on loopback (a screenshot lands in the test's folder)."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from priormap.changes import KIND_APPEARANCE, TileChange, TraversalChanges
from priormap.mapformat import TileKey
from priormap_client import MapTileClient
from priormap_maptile.bev_image import BACKGROUND, png
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.browser import CHROMIUM, DevTools, Page
from tests.support.procs import MapTileProcess, maptile_process

TOKEN = "viewer-read-secret"
WRITE = "viewer-write-secret"
TILES = [TileKey("PIT", tx, ty) for tx in range(0, 2) for ty in range(0, 2)]
BUSY = TileKey("PIT", 1, 0)  # one more traversal than the others
AUTH = {"authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def maptile(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MapTileProcess]:
    root = tmp_path_factory.mktemp("viewer")
    env = {"PRIORMAP_MAPTILE_READ_TOKEN": TOKEN, "PRIORMAP_MAPTILE_WRITE_TOKEN": WRITE}
    with maptile_process(root / "map.zarr", root, zenoh=False, env=env) as mp:
        with MapTileClient(mp.grpc_target, token=WRITE) as client:
            for i in range(2):
                client.ingest_traversal(
                    *synthetic_traversal(i, city="PIT", tiles=TILES, points_per_tile=3000)
                )
            meta, layers = synthetic_traversal(2, city="PIT", tiles=[BUSY], points_per_tile=3000)
            found = TileChange(BUSY, np.array([[150, 50]]), [KIND_APPEARANCE], observed_cells=10)
            changes = TraversalChanges(meta.traversal_id, "PIT", meta.start_time_ns, (found,))
            client.ingest_traversal(meta, layers, changes=changes)
        yield mp


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_png_encoder_writes_what_a_decoder_reads_back() -> None:
    image = np.zeros((3, 2, 3), np.uint8)
    image[1, 0] = (255, 10, 0)
    data = png(image)
    assert _png_size(data) == (2, 3)
    idat = data[data.index(b"IDAT") + 4 : data.index(b"IEND") - 8]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(3, 1 + 2 * 3)
    assert (rows[:, 0] == 0).all() and tuple(rows[1, 1:4]) == (255, 10, 0)


def test_tile_endpoints_answer_with_the_token_and_refuse_without(maptile: MapTileProcess) -> None:
    with httpx.Client(base_url=maptile.http_base, timeout=30) as http:
        assert http.get("/v1/tiles/PIT/1/0").status_code == 401
        assert http.get("/v1/tiles/PIT/1/0/bev.png").status_code == 401
        tile = http.get("/v1/tiles/PIT/1/0", headers=AUTH).json()
        assert tile["traversal_count"] == 3 and [r["traversal_id"] for r in tile["layers"]] == [
            "trav-0000",
            "trav-0001",
            "trav-0002",
        ]
        assert (
            tile["last_seen_ns"] == max(r["end_time_ns"] for r in tile["layers"]) and tile["merged"] is None
        )
        for colour in ("height", "rgb", "descriptor"):
            picture = http.get(
                "/v1/tiles/PIT/1/0/bev.png", params={"color": colour, "size": 64}, headers=AUTH
            )
            assert picture.status_code == 200 and picture.headers["content-type"] == "image/png"
            assert _png_size(picture.content) == (64, 64)
        assert http.get("/v1/tiles/PIT/7/7", headers=AUTH).json()["field"] == "tile"  # no layer there
        assert http.get("/v1/tiles/XYZ/0/0", headers=AUTH).status_code == 404
        assert http.get("/v1/tiles/PIT/0/0/bev.png", params={"size": 5000}, headers=AUTH).status_code == 422
        assert http.get("/v1/tiles/PIT/0/0/bev.png", params={"color": "x"}, headers=AUTH).status_code == 422
        page = http.get("/map")  # the page and its assets hold no map data: open, like /docs
        assert page.status_code == 200 and 'src="/map/viewer.js"' in page.text
        assert http.get("/map/viewer.js").headers["content-type"].startswith("text/javascript")
        assert (
            http.get("/map/index.html").status_code == 404
            and http.get("/map/..%2Fservice.py").status_code == 404
        )


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_the_viewer_renders_tiles_and_a_clicked_tiles_traversals(
    maptile: MapTileProcess, tmp_path: Path
) -> None:
    browser = DevTools(tmp_path / "profile")
    try:
        page = Page(browser, f"{maptile.http_base}/map#token={TOKEN}")
        assert page.wait_for("document.querySelectorAll('#tiles .tile').length") == len(TILES)
        counts = page.evaluate(
            "Object.fromEntries([...document.querySelectorAll('.tile')]"
            ".map(t => [t.dataset.tx + ',' + t.dataset.ty, Number(t.dataset.value)]))"
        )
        assert counts == {"0,0": 2, "0,1": 2, "1,0": 3, "1,1": 2}
        page.evaluate(
            "(() => { const m = document.getElementById('mode'); m.value = 'changes';"
            " m.dispatchEvent(new Event('change')); })()"
        )
        scores = page.evaluate(
            "Object.fromEntries([...document.querySelectorAll('.tile')]"
            ".map(t => [t.dataset.tx + ',' + t.dataset.ty, Number(t.dataset.value)]))"
        )
        assert scores == {"0,0": 0, "0,1": 0, "1,0": 0.1, "1,1": 0}
        assert "10.0 %" in page.evaluate("document.getElementById('legend').textContent")
        page.evaluate('document.querySelector(\'.tile[data-tx="1"][data-ty="0"]\').click()')
        assert page.wait_for("document.querySelectorAll('#details tr.traversal').length") == 3
        assert (
            page.wait_for("document.getElementById('bev') && document.getElementById('bev').naturalWidth")
            == 256
        )
        assert "3 traversals" in page.evaluate("document.getElementById('tile-facts').textContent")
        drawn = page.evaluate(
            "(() => { const i = document.getElementById('bev'), c = document.createElement('canvas');"
            " c.width = i.naturalWidth; c.height = i.naturalHeight; const g = c.getContext('2d');"
            " g.drawImage(i, 0, 0); const d = g.getImageData(0, 0, c.width, c.height).data; let n = 0;"
            f" const r = {BACKGROUND[0]}, gr = {BACKGROUND[1]};"
            " for (let k = 0; k < d.length; k += 4) if (d[k] !== r || d[k + 1] !== gr) n++; return n; })()"
        )
        assert drawn > 1000  # the picture shows points, not only background
        page.screenshot(tmp_path / "viewer.png")
        assert (tmp_path / "viewer.png").stat().st_size > 0
        urls = page.requested_urls()
        assert [u for u in urls if not u.startswith((maptile.http_base, "blob:"))] == [], urls
    finally:
        browser.close()
