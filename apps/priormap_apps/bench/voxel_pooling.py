"""Voxel pooling against Open3D's `voxel_down_sample`: time, ratio to the goal, and error of the means.

Beside them spconv's `PointToVoxel` (float32, at most 32 points kept per voxel; the means taken after).
Three inputs of the same size, each with RGB: `sparse` (uniform in 100 x 100 x 10 m, about one point per
0.2 m voxel), `surface` (a street plane with 32 points per voxel, arriving in 32 sweeps, each one
frame's scan over the whole street) and `surface-shuffled` (the same points in random order). The error
of every path is the largest difference of its voxel means from a float64 reference (sort + reduceat).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from priormap.typing import NDArrayF64
from priormap_mapbuilder.voxel import cell_keys, voxel_sums, voxel_sums_numpy, voxel_sums_torch
from priormap_mapbuilder.voxel_grid import default_threads

VOXEL_M = 0.2
GOAL_X_OPEN3D = 10.0
"""The grid path should be at least this many times faster than Open3D on every input."""
INPUTS = ("sparse", "surface", "surface-shuffled")
POINTS_PER_SURFACE_VOXEL = 32


def make_input(kind: str, n: int, seed: int = 0) -> tuple[NDArrayF64, NDArrayF64]:
    """(N, 3) points and (N, 3) RGB of one benchmark input (N rounded to whole surface voxels)."""
    rng = np.random.default_rng(seed)
    if kind == "sparse":
        xyz = rng.uniform(0, 100, (n, 3)) * np.array([1.0, 1.0, 0.1])
    elif kind in ("surface", "surface-shuffled"):
        k = POINTS_PER_SURFACE_VOXEL
        side = max(1, int(np.sqrt(n // k)))
        gx, gy = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        corners = np.stack([gx.ravel(), gy.ravel()], axis=1) * VOXEL_M  # (V, 2), scan order
        xy = corners[None] + rng.uniform(0, VOXEL_M, (k, len(corners), 2))  # sweep-major
        z = rng.uniform(0, 0.05, (k, len(corners), 1))
        xyz = np.concatenate([xy, z], axis=2).reshape(-1, 3)
        if kind == "surface-shuffled":
            xyz = xyz[rng.permutation(len(xyz))]
    else:
        raise ValueError(f"unknown input {kind!r}; known: {', '.join(INPUTS)}")
    return xyz, rng.uniform(0, 1, (len(xyz), 3))


def _best_s(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def _open3d(xyz: NDArrayF64, rgb: NDArrayF64, repeats: int) -> tuple[float, NDArrayF64, NDArrayF64] | None:
    try:
        import open3d as o3d
    except ImportError:
        return None
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(rgb)
    seconds, down = _best_s(lambda: cloud.voxel_down_sample(VOXEL_M), repeats)
    return seconds, np.asarray(down.points), np.asarray(down.colors)


def _spconv(xyz: NDArrayF64, rgb: NDArrayF64, repeats: int) -> float:
    """Seconds of spconv's `PointToVoxel` (float32, up to 32 points kept per voxel) and the means after."""
    import torch

    from priormap_perception.model.spconv_compat import import_spconv

    import_spconv()
    from spconv.pytorch.utils import PointToVoxel

    lo, hi = xyz.min(axis=0) - VOXEL_M / 2, xyz.max(axis=0) + VOXEL_M
    points = torch.from_numpy(np.concatenate([xyz, rgb], axis=1)).float()
    pool = PointToVoxel(
        vsize_xyz=[VOXEL_M] * 3,
        coors_range_xyz=[*lo.tolist(), *hi.tolist()],
        num_point_features=points.shape[1],
        max_num_voxels=len(points),
        max_num_points_per_voxel=POINTS_PER_SURFACE_VOXEL,
    )

    def means() -> object:
        voxels, _coords, counts = pool(points)
        return voxels.sum(dim=1) / counts[:, None]

    return _best_s(means, repeats)[0]


def _max_error(xyz: NDArrayF64, rgb: NDArrayF64, ref_xyz: NDArrayF64, ref_rgb: NDArrayF64) -> float | None:
    """Largest difference of position and colour means, matched by position order (None: counts differ)."""
    if xyz.shape != ref_xyz.shape:
        return None
    a, b = np.lexsort(xyz.T[::-1]), np.lexsort(ref_xyz.T[::-1])
    return float(max(np.abs(xyz[a] - ref_xyz[b]).max(), np.abs(rgb[a] - ref_rgb[b]).max()))


REPEATS = 7
"""Calls per path and input; each path's best counts (Open3D's best varies by ~1.5x between runs)."""


def measure(kind: str, n: int, repeats: int = REPEATS) -> dict[str, Any]:
    """Times of the grid, torch and Open3D paths on one input, the grid's ratio and the errors."""
    xyz, rgb = make_input(kind, n)
    origin = xyz.min(axis=0) - VOXEL_M / 2  # Open3D's grid: half a voxel below the minimum bound
    ref_xyz, ref_rgb = voxel_sums_numpy(cell_keys(xyz, VOXEL_M, origin)[1], xyz, rgb).means()
    out: dict[str, Any] = {
        "input": kind,
        "points": len(xyz),
        "voxels": len(ref_xyz),
        "grid_threads": default_threads(),
        "repeats": repeats,
    }
    paths = {
        "grid": lambda: voxel_sums(xyz, rgb, VOXEL_M, origin),
        "torch": lambda: voxel_sums_torch(cell_keys(xyz, VOXEL_M, origin)[1], xyz, rgb),
    }
    sums = {}
    for name, fn in paths.items():
        out[f"{name}_s"], sums[name] = _best_s(fn, repeats)
        mean_xyz, mean_rgb = sums[name].means()
        out[f"{name}_max_error"] = _max_error(mean_xyz, mean_rgb, ref_xyz, ref_rgb)
    g, t = sums["grid"], sums["torch"]
    out["grid_bitwise_torch"] = bool(
        np.array_equal(g.keys, t.keys)
        and np.array_equal(g.xyz_sum, t.xyz_sum)
        and np.array_equal(g.attr_sum, t.attr_sum)
    )
    out["spconv_s"] = _spconv(xyz, rgb, repeats)
    o3d = _open3d(xyz, rgb, repeats)
    if o3d is None:
        out["open3d"] = "not installed (pip install -e '.[bench]')"
        return out
    out["open3d_s"] = o3d[0]
    out["open3d_max_error"] = _max_error(o3d[1], o3d[2], ref_xyz, ref_rgb)
    out["grid_x_open3d"] = o3d[0] / out["grid_s"]
    out["torch_x_open3d"] = o3d[0] / out["torch_s"]
    out["goal_met"] = out["grid_x_open3d"] >= GOAL_X_OPEN3D
    return out


def table(rows: list[dict[str, Any]]) -> list[str]:
    """One line per input: times, the grid's speed-up over Open3D against the goal, the errors."""
    runs = f"best of {rows[0]['repeats']}, grid on {rows[0]['grid_threads']} threads" if rows else ""
    lines = [f"voxel pooling at {VOXEL_M} m ({runs}; goal: grid >= {GOAL_X_OPEN3D:g}x Open3D)"]
    for r in rows:
        line = f"  {r['input']:<17} {r['points']:>9} pts {r['voxels']:>9} voxels"
        line += f"  grid {r['grid_s'] * 1e3:7.1f} ms  torch {r['torch_s'] * 1e3:7.1f} ms"
        line += f"  spconv {r['spconv_s'] * 1e3:7.1f} ms"
        if "open3d_s" in r:
            verdict = "met" if r["goal_met"] else "NOT met"
            line += f"  Open3D {r['open3d_s'] * 1e3:7.1f} ms  grid {r['grid_x_open3d']:.1f}x ({verdict})"
            err = r["open3d_max_error"]
            line += f"  max error grid {r['grid_max_error']:.1e}, Open3D {err:.1e}" if err is not None else ""
        lines.append(line + ("" if r["grid_bitwise_torch"] else "  GRID != TORCH"))
    return lines
