"""Anchors: the 11-d box layout, k-means box anchors from training boxes, and polyline anchors.

Box anchor layout (SparseDrive `box3d.py`): x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz, in the
ego frame (x forward, y left), metres and m/s; l is along the heading.
"""

from __future__ import annotations

import numpy as np

from priormap.typing import NDArrayF32, NDArrayF64

X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX, VY, VZ = range(11)
BOX_DIMS = 11


def kmeans(points: NDArrayF64, k: int, iterations: int = 50, seed: int = 0) -> NDArrayF64:
    """Lloyd's k-means with k-means++ seeding; (M, D) points -> (k, D) centres (M >= 1)."""
    rng = np.random.default_rng(seed)
    m = points.shape[0]
    centres = [points[rng.integers(m)]]
    for _ in range(1, k):
        d2 = np.min(((points[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        total = d2.sum()
        centres.append(points[rng.choice(m, p=d2 / total)] if total > 0 else points[rng.integers(m)])
    c = np.array(centres)
    for _ in range(iterations):
        assign = ((points[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        for j in range(k):
            members = points[assign == j]
            if len(members):
                c[j] = members.mean(0)
    return c


def box_anchors_from_centres(centres_m: NDArrayF64, k: int, range_m: float, seed: int = 0) -> NDArrayF32:
    """K-means anchors of training box centres within `range_m` (SparseDrive `kmeans_det.py`).

    Each anchor: the cluster centre, log size 1 (about 2.7 m), yaw 90 degrees (sin 1, cos 0), zero velocity.
    Falls back to `default_box_anchors` when there are fewer centres than anchors.
    """
    near = centres_m[np.linalg.norm(centres_m[:, :2], axis=1) < range_m]
    if len(near) < k:
        return default_box_anchors(k, range_m)
    c = kmeans(near.astype(np.float64), k, seed=seed)
    return _with_box_defaults(c)


def default_box_anchors(k: int, range_m: float) -> NDArrayF32:
    """Anchors on a sunflower (Fermat spiral) pattern of the detection disc, z = 0 (deterministic)."""
    i = np.arange(k) + 0.5
    r = range_m * np.sqrt(i / k)
    theta = i * np.pi * (3.0 - np.sqrt(5.0))
    c = np.stack([r * np.cos(theta), r * np.sin(theta), np.zeros(k)], axis=1)
    return _with_box_defaults(c)


def _with_box_defaults(centres: NDArrayF64) -> NDArrayF32:
    out = np.zeros((len(centres), BOX_DIMS), np.float32)
    out[:, :3] = centres
    out[:, W : H + 1] = 1.0
    out[:, SIN_YAW] = 1.0
    return out


def polyline_anchors(
    k: int, num_points: int, roi_m: tuple[float, float], centroids_m: NDArrayF64 | None = None, seed: int = 0
) -> NDArrayF32:
    """(k, K, 2) straight 8 m polylines along ego x through k centres.

    The centres are the k-means of GT polyline centroids when given (SparseDrive `kmeans_map.py`, with the
    segment along the AV2 forward axis), else a regular grid over the mapping region.
    """
    if centroids_m is not None and len(centroids_m) >= k:
        centres = kmeans(centroids_m.astype(np.float64), k, seed=seed)
    else:
        cols = int(np.ceil(np.sqrt(k * roi_m[0] / roi_m[1])))
        rows = int(np.ceil(k / cols))
        gx = (np.arange(cols) + 0.5) / cols * 2 * roi_m[0] - roi_m[0]
        gy = (np.arange(rows) + 0.5) / rows * 2 * roi_m[1] - roi_m[1]
        centres = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)[:k]
    delta = np.linspace(-4.0, 4.0, num_points)
    out = np.zeros((k, num_points, 2), np.float32)
    out[:, :, 0] = centres[:, None, 0] + delta[None]
    out[:, :, 1] = centres[:, None, 1]
    return out
