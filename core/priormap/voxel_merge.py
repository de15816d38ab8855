"""Voxel means of point columns: the merge of a patch (`merge_voxel_m`) and of tile compaction.

Rows are grouped by voxel (`voxel_groups` of `voxel_keys`); every column is averaged per voxel, weighted
by the points each row stands for, and count columns are summed per source.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayAny, NDArrayF32, NDArrayI64


def voxel_groups(keys: NDArrayAny) -> tuple[NDArrayI64, NDArrayI64]:
    """Group rows by voxel: (order, starts).

    Args:
        keys: (N, 3) integer voxel coordinates, N >= 1.

    Returns:
        order: (N,) the rows sorted by voxel (x, then y, then z), stable within a voxel.
        starts: (V,) positions in `order` where each voxel's run of rows begins.
    """
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo
    if np.all(span < 1 << 21):  # one int64 per key: a single stable argsort instead of a lexsort
        k = (keys - lo).astype(np.int64)
        packed = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
        order = np.argsort(packed, kind="stable")
        ordered = packed[order]
        boundary = ordered[1:] != ordered[:-1]
    else:
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        ordered_keys = keys[order]
        boundary = np.any(ordered_keys[1:] != ordered_keys[:-1], axis=1)
    starts = np.concatenate(([0], np.flatnonzero(boundary) + 1)).astype(np.int64)
    return order.astype(np.int64), starts


def voxel_keys(xyz: NDArrayF32, voxel_m: float) -> NDArrayAny:
    """Integer voxel coordinates floor(p / voxel_m), computed in float64, as an (N, 3) int64 array."""
    return np.floor(xyz.astype(np.float64) / voxel_m).astype(np.int64)


def merge_voxels(
    xyz_city: NDArrayF32,
    columns: Mapping[str, NDArrayAny],
    voxel_m: float,
    *,
    weights: NDArrayAny | None = None,
    sources: NDArrayAny | None = None,
) -> dict[str, NDArrayAny]:
    """Average every column over the points of each voxel of edge `voxel_m` (city-frame grid).

    Means are accumulated in float64; rgb is rounded to the nearest integer (ties to even), the
    float16 columns are rounded from the float64 mean. Output rows are sorted by voxel key (x, y, z).
    The per-voxel columns reduce by their meaning instead: `first_seen_ns` by min, `last_seen_ns` by
    max, `traversal_count` by summing, over the voxel's sources, each source's largest value (a
    traversal's own layer counts once however many of its points the voxel holds).

    Args:
        xyz_city: (N, 3) float32 positions.
        columns: other columns with N rows (any subset of the patch columns).
        voxel_m: voxel edge in metres.
        weights: (N,) points each row stands for (a merged layer's rows stand for several); None: 1.
        sources: (N,) non-decreasing index of each row's layer; None: every row its own.

    Returns:
        The merged columns, including xyz_city (mean position of each voxel's points).
    """
    n = int(xyz_city.shape[0])
    if n == 0:
        empty: dict[str, NDArrayAny] = {"xyz_city": xyz_city.copy()}
        empty.update({k: v.copy() for k, v in columns.items()})
        return empty
    if sources is not None and np.any(np.diff(sources) < 0):
        raise InvalidArgument("sources", "must be non-decreasing (rows grouped by layer)")
    order, starts = voxel_groups(voxel_keys(xyz_city, voxel_m))
    w = None if weights is None else weights[order].astype(np.float64)
    totals: NDArrayAny = (
        np.diff(np.concatenate((starts, [n]))).astype(np.float64) if w is None else np.add.reduceat(w, starts)
    )

    def mean(values: NDArrayAny) -> NDArrayAny:
        v = values[order].astype(np.float64)
        if w is not None:
            v *= w if v.ndim == 1 else w[:, None]
        sums = np.add.reduceat(v, starts, axis=0)
        return sums / (totals if v.ndim == 1 else totals[:, None])

    out: dict[str, NDArrayAny] = {"xyz_city": mean(xyz_city).astype(np.float32)}
    for name, values in columns.items():
        if values.shape[0] != n:
            raise InvalidArgument(name, f"has {values.shape[0]} rows, xyz_city has {n}")
        if name == "first_seen_ns":
            out[name] = np.minimum.reduceat(values[order], starts)
        elif name == "last_seen_ns":
            out[name] = np.maximum.reduceat(values[order], starts)
        elif name == "traversal_count":
            out[name] = _count_per_source(values[order], starts, None if sources is None else sources[order])
        elif values.dtype == np.uint8:
            out[name] = np.clip(np.rint(mean(values)), 0, 255).astype(np.uint8)
        else:
            out[name] = mean(values).astype(values.dtype)
    return out


def _count_per_source(counts: NDArrayAny, starts: NDArrayI64, sources: NDArrayAny | None) -> NDArrayAny:
    """Per voxel, the sum over its sources of each source's largest count (rows in voxel order)."""
    if sources is None:
        return np.add.reduceat(counts, starts).astype(counts.dtype)
    change = np.zeros(len(counts), dtype=bool)
    change[starts] = True
    change[1:] |= sources[1:] != sources[:-1]
    runs = np.flatnonzero(change)  # each (voxel, source) run of rows
    per_run = np.maximum.reduceat(counts, runs)
    return np.add.reduceat(per_run, np.searchsorted(runs, starts)).astype(counts.dtype)
