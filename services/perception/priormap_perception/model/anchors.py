"""Anchors: the 11-d box layout, k-means box anchors from training boxes, and polyline anchors.

Box anchor layout (SparseDrive `box3d.py`): x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz, in the
ego frame (x forward, y left), metres and m/s; l is along the heading.
"""

from __future__ import annotations

import logging

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32, NDArrayF64, NDArrayI64

LOG = logging.getLogger(__name__)

X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX, VY, VZ = range(11)
BOX_DIMS = 11


def kmeans(
    points: NDArrayF64, k: int, iterations: int = 50, seed: int = 0, tol_m: float = 1e-4
) -> NDArrayF64:
    """Lloyd's k-means with k-means++ seeding (vectorised numpy, deterministic for a seed).

    Stops after `iterations` updates or once no centre moves more than `tol_m`. A cluster that empties is
    re-seeded at the point farthest from its centre.

    Args:
        points: (M, D) points.
        k: number of clusters, 1 <= k <= M.
        iterations: maximum number of Lloyd updates.
        seed: seed of the k-means++ draws.
        tol_m: convergence threshold on the largest centre move.

    Returns:
        (k, D) centres.

    Raises:
        InvalidArgument: k outside [1, M].
    """
    m = points.shape[0]
    if not 1 <= k <= m:
        raise InvalidArgument("k", f"k-means needs 1 <= k <= {m} points, got k={k}")
    rng = np.random.default_rng(seed)
    centres = np.empty((k, points.shape[1]), np.float64)
    centres[0] = points[rng.integers(m)]
    d2 = ((points - centres[0]) ** 2).sum(1)  # (M,) squared distance to the nearest chosen centre
    for j in range(1, k):
        total = d2.sum()
        pick = rng.choice(m, p=d2 / total) if total > 0 else rng.integers(m)
        centres[j] = points[pick]
        d2 = np.minimum(d2, ((points - centres[j]) ** 2).sum(1))
    for _ in range(iterations):
        assign, d2 = _nearest_centre(points, centres)
        counts = np.bincount(assign, minlength=k)  # (k,)
        sums = np.stack(
            [np.bincount(assign, weights=points[:, d], minlength=k) for d in range(points.shape[1])], 1
        )  # (k, D)
        updated = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres)
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            updated[empty] = points[np.argsort(d2)[::-1][: len(empty)]]
        moved = float(np.abs(updated - centres).max())
        centres = updated
        if moved <= tol_m:
            break
    return centres


def _nearest_centre(points: NDArrayF64, centres: NDArrayF64) -> tuple[NDArrayI64, NDArrayF64]:
    """(M,) index of and squared distance to each point's nearest centre, in chunks of about 4M pairs."""
    chunk = max(1, (1 << 22) // len(centres))
    c2 = (centres**2).sum(1)  # (k,)
    index = np.empty(len(points), np.int64)
    dist2 = np.empty(len(points), np.float64)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        d2 = (p**2).sum(1)[:, None] - 2.0 * p @ centres.T + c2[None]  # (chunk, k)
        index[s : s + chunk] = d2.argmin(1)
        dist2[s : s + chunk] = np.maximum(d2[np.arange(len(p)), index[s : s + chunk]], 0.0)
    return index, dist2


def box_anchors_from_centres(
    centres_m: NDArrayF64, k: int, range_m: float, seed: int = 0, max_points: int = 50_000
) -> NDArrayF32:
    """K-means anchors of training box centres within `range_m` (SparseDrive `kmeans_det.py`).

    Each anchor: a cluster centre (x, y, z), log size 1 (about 2.7 m), yaw 90 degrees (sin 1, cos 0) and zero
    velocity. Above `max_points` centres, k-means runs on a seeded random subset of that many. With fewer
    distinct centres than anchors, the centres themselves are anchors and the rest is filled with
    `default_box_anchors` (logged as a warning).

    Args:
        centres_m: (M, 3) box centres in the ego frame.
        k: number of anchors.
        range_m: detection radius (in x, y; boxes beyond it are no training targets).
        seed: seed of the subset and of k-means.
        max_points: largest number of centres k-means runs on.

    Returns:
        (k, 11) anchors.
    """
    near = centres_m[np.linalg.norm(centres_m[:, :2], axis=1) < range_m].astype(np.float64)
    distinct = np.unique(near, axis=0)
    if len(distinct) < k:
        LOG.warning(
            "%d distinct box centres within %.0f m are fewer than %d anchors: using them and %d default "
            "(spiral) anchors",
            len(distinct),
            range_m,
            k,
            k - len(distinct),
        )
        filler = default_box_anchors(k - len(distinct), range_m)
        return np.concatenate([_with_box_defaults(distinct), filler]) if len(distinct) else filler
    rng = np.random.default_rng(seed)
    if len(near) > max_points:
        near = near[rng.choice(len(near), max_points, replace=False)]
    return _with_box_defaults(kmeans(near, k, seed=seed))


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
