from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import pytest

from priormap_mapbuilder.voxel import VoxelAccumulator, cell_keys, voxel_mean


def _reference(
    xyz: np.ndarray, attrs: np.ndarray, size: float, origin: np.ndarray
) -> dict[tuple[int, ...], np.ndarray]:
    groups: dict[tuple[int, ...], list[np.ndarray]] = defaultdict(list)
    for p, a in zip(xyz, attrs, strict=True):
        key = tuple(int(v) for v in np.floor((p - origin) / size))
        groups[key].append(np.concatenate([p, a]))
    return {k: np.mean(v, axis=0) for k, v in groups.items()}


@pytest.mark.parametrize("backend", ["torch", "numpy"])
def test_voxel_mean_matches_a_naive_reference(backend: str) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-3, 3, (3000, 3)) + np.array([120.0, -40.0, 1.0])
    attrs = rng.uniform(0, 1, (3000, 5))
    means_xyz, means_attr = voxel_mean(xyz, attrs, 0.5, backend=backend)
    ref = _reference(xyz, attrs, 0.5, np.zeros(3))
    assert len(means_xyz) == len(ref)
    got = {
        tuple(int(v) for v in np.floor(p / 0.5)): np.concatenate([p, a])
        for p, a in zip(means_xyz, means_attr, strict=True)
    }
    assert got.keys() == ref.keys()
    for key, value in ref.items():
        np.testing.assert_allclose(got[key], value, rtol=0, atol=1e-9)


def test_accumulator_in_chunks_equals_pooling_all_at_once() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 4, (5000, 3))
    attrs = rng.uniform(0, 1, (5000, 2))
    acc = VoxelAccumulator(0.2)
    for part in np.array_split(np.arange(5000), 13):  # > 8 parts exercises the intermediate merge
        acc.add(xyz[part], attrs[part])
    chunked_xyz, chunked_attr = acc.result().means()
    all_xyz, all_attr = voxel_mean(xyz, attrs, 0.2)
    np.testing.assert_allclose(chunked_xyz, all_xyz, atol=1e-12)
    np.testing.assert_allclose(chunked_attr, all_attr, atol=1e-12)
    assert acc.result().count.sum() == 5000


def test_cells_on_the_map_grid_never_straddle_a_tile() -> None:
    xyz = np.array([[49.99, 0.1, 0.0], [50.01, 0.1, 0.0], [-0.01, 0.1, 0.0]])
    cells, keys = cell_keys(xyz, 0.2)
    assert cells[:, 0].tolist() == [249, 250, -1]
    assert len(set(keys.tolist())) == 3


def test_matches_open3d_voxel_down_sample_and_is_not_slower() -> None:
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    xyz = rng.uniform(0, 20, (200_000, 3))
    rgb = rng.uniform(0, 1, (200_000, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(rgb)
    t0 = time.perf_counter()
    down = cloud.voxel_down_sample(0.2)
    t_o3d = time.perf_counter() - t0
    # Open3D's grid starts half a voxel below the cloud's minimum bound.
    origin = xyz.min(axis=0) - 0.1
    t0 = time.perf_counter()
    ours_xyz, ours_rgb = voxel_mean(xyz, rgb, 0.2, origin)
    t_ours = time.perf_counter() - t0
    theirs_xyz, theirs_rgb = np.asarray(down.points), np.asarray(down.colors)
    order_o = np.lexsort(theirs_xyz.T[::-1])
    order_u = np.lexsort(ours_xyz.T[::-1])
    assert len(theirs_xyz) == len(ours_xyz)
    np.testing.assert_allclose(ours_xyz[order_u], theirs_xyz[order_o], atol=1e-9)
    np.testing.assert_allclose(ours_rgb[order_u], theirs_rgb[order_o], atol=1e-9)
    assert t_ours < 3.0 * t_o3d + 0.05  # loose on a shared CPU; `priormap bench mapbuilder` measures properly
