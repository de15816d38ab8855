"""A tile's prior as a top-down picture (PNG), for the coverage viewer: one pixel per cell, seen from above.

Points are coloured by height, by their RGB, or by the first three descriptor components (each stretched
between its 2nd and 98th percentile). The highest point of a cell wins, as a view from above would show.
The PNG is written with zlib alone, so the service needs no imaging library.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping

import numpy as np

from priormap.errors import InvalidArgument
from priormap.mapformat import TILE_SIZE_M
from priormap.typing import NDArrayAny

COLOURINGS = ("height", "rgb", "descriptor")
BACKGROUND = (24, 24, 28)
# A blue -> green -> yellow ramp for heights (low to high), five stops.
RAMP = np.array([[48, 18, 130], [33, 102, 172], [34, 168, 132], [122, 209, 81], [253, 231, 37]], np.float64)


def _stretch(values: NDArrayAny) -> NDArrayAny:
    """(N, C) -> (N, C) in [0, 1], each column between its 2nd and 98th percentile."""
    values = np.asarray(values, np.float64)
    lo, hi = np.percentile(values, 2, axis=0), np.percentile(values, 98, axis=0)
    out: NDArrayAny = np.clip((values - lo) / np.maximum(hi - lo, 1e-9), 0.0, 1.0)
    return out


def point_colours(columns: Mapping[str, NDArrayAny], colouring: str) -> NDArrayAny:
    """(N, 3) uint8 colours of a patch's points.

    Raises:
        InvalidArgument: an unknown colouring, or one the patch has no column for.
    """
    if colouring == "height":
        t = _stretch(columns["xyz_ego"][:, 2:3])[:, 0] * (len(RAMP) - 1)
        i = np.minimum(t.astype(np.int64), len(RAMP) - 2)
        w = (t - i)[:, None]
        ramp: NDArrayAny = np.rint(RAMP[i] * (1 - w) + RAMP[i + 1] * w).astype(np.uint8)
        return ramp
    if colouring == "rgb" and "rgb" in columns:
        return np.asarray(columns["rgb"], np.uint8)
    if colouring == "descriptor" and "descriptor" in columns and columns["descriptor"].shape[1] >= 3:
        stretched: NDArrayAny = np.rint(_stretch(columns["descriptor"][:, :3]) * 255).astype(np.uint8)
        return stretched
    if colouring not in COLOURINGS:
        raise InvalidArgument("color", f"{colouring!r} is not one of {', '.join(COLOURINGS)}")
    raise InvalidArgument("color", f"this map has no {colouring} to colour by")


def render_tile(columns: Mapping[str, NDArrayAny], colouring: str, size_px: int) -> bytes:
    """The PNG of a tile patch centred on the tile (xyz_ego = city xyz minus the tile centre)."""
    image = np.empty((size_px, size_px, 3), np.uint8)
    image[:] = BACKGROUND
    xyz = np.asarray(columns["xyz_ego"], np.float64)
    if len(xyz):
        colours = point_colours(columns, colouring)
        order = np.argsort(xyz[:, 2], kind="stable")  # low first: the highest point of a cell is drawn last
        cell = (xyz[order, :2] / TILE_SIZE_M + 0.5) * size_px
        col = np.clip(cell[:, 0].astype(np.int64), 0, size_px - 1)
        row = np.clip(size_px - 1 - cell[:, 1].astype(np.int64), 0, size_px - 1)  # north up
        image[row, col] = colours[order]
    return png(image)


def png(image: NDArrayAny) -> bytes:
    """An (H, W, 3) uint8 image as PNG bytes (8-bit RGB, no filtering)."""
    h, w, _ = image.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * 3)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )
