"""Dynamic-object masking: pixels inside the image projection of 3D boxes are dropped.

Each box is clipped against the near plane (z = 0.1 m), its corners and edge intersections are projected,
and the convex hull is filled: this removes the object's pixels whatever depth the reconstruction gave them.
A margin of a few pixels around each hull goes too: stereo matches a window, so the background pixels
next to an object take its depth (with a 5 px window, up to 2 px out), which left a fringe of the object
standing in the map.

Notation:
    M: boxes.
    H, W: image size.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from priormap.geometry import PinholeIntrinsics
from priormap.typing import NDArrayBool, NDArrayF64

NEAR_M = 0.1
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _hull(points: NDArrayF64) -> NDArrayF64:
    """Convex hull (counter-clockwise in a y-up frame) of (P, 2) points, monotone chain."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def box_mask(corners_cam_m: NDArrayF64, intrinsics: PinholeIntrinsics, margin_px: int = 0) -> NDArrayBool:
    """(H, W) mask of pixels whose centre lies in the projection of any of the (M, 8, 3) boxes.

    `margin_px` grows the mask by that many pixels on every side (a square neighbourhood).
    """
    h, w = intrinsics.height_px, intrinsics.width_px
    mask = np.zeros((h, w), dtype=bool)
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    for corners in corners_cam_m:
        z = corners[:, 2]
        if np.all(z <= NEAR_M):
            continue
        pts = [corners[z > NEAR_M]]
        for a, b in _EDGES:
            za, zb = z[a], z[b]
            if (za > NEAR_M) != (zb > NEAR_M):
                s = (NEAR_M - za) / (zb - za)
                pts.append((corners[a] + s * (corners[b] - corners[a]))[None])
        p = np.concatenate(pts)
        u = intrinsics.fx_px * p[:, 0] / p[:, 2] + intrinsics.cx_px
        v = intrinsics.fy_px * p[:, 1] / p[:, 2] + intrinsics.cy_px
        if u.max() < 0 or u.min() > w or v.max() < 0 or v.min() > h:
            continue
        hull = _hull(np.stack([u, v], axis=1))
        if len(hull) < 3:
            continue
        c0, r0 = max(0, int(np.floor(u.min()))), max(0, int(np.floor(v.min())))
        c1, r1 = min(w, int(np.ceil(u.max())) + 1), min(h, int(np.ceil(v.max())) + 1)
        su, sv = uu[r0:r1, c0:c1], vv[r0:r1, c0:c1]
        inside = np.ones(su.shape, dtype=bool)
        for i in range(len(hull)):
            (x0, y0), (x1, y1) = hull[i], hull[(i + 1) % len(hull)]
            inside &= (x1 - x0) * (sv - y0) - (y1 - y0) * (su - x0) >= 0
        mask[r0:r1, c0:c1] |= inside
    if margin_px > 0 and mask.any():
        mask = ndimage.binary_dilation(mask, np.ones((2 * margin_px + 1,) * 2, bool))
    return mask
