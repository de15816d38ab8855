from __future__ import annotations

import multiprocessing
import os
from collections import defaultdict

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap_mapbuilder import voxel_grid
from priormap_mapbuilder.voxel import (
    VoxelAccumulator,
    VoxelSums,
    cell_keys,
    voxel_mean,
    voxel_sums,
    voxel_sums_torch,
)


def _reference(
    xyz: np.ndarray, attrs: np.ndarray, size: float, origin: np.ndarray
) -> dict[tuple[int, ...], np.ndarray]:
    groups: dict[tuple[int, ...], list[np.ndarray]] = defaultdict(list)
    for p, a in zip(xyz, attrs, strict=True):
        key = tuple(int(v) for v in np.floor((p - origin) / size))
        groups[key].append(np.concatenate([p, a]))
    return {k: np.mean(v, axis=0) for k, v in groups.items()}


@pytest.mark.parametrize("backend", ["grid", "torch", "numpy"])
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


def test_torch_sums_are_bitwise_those_of_a_sequential_sum_in_input_order() -> None:
    # Each cell's points are added in input order, so the sums equal the numpy path's stable-sorted
    # reduceat exactly, not only to tolerance.
    from priormap_mapbuilder.voxel import voxel_sums_numpy, voxel_sums_torch

    rng = np.random.default_rng(3)
    xyz = rng.normal(0, 2, (20_000, 3)) * np.array([10.0, 10.0, 1.0])
    attrs = rng.uniform(0, 255, (20_000, 4))
    _, keys = cell_keys(xyz, 0.2)
    fast, slow = voxel_sums_torch(keys, xyz, attrs), voxel_sums_numpy(keys, xyz, attrs)
    assert np.array_equal(fast.keys, slow.keys) and np.array_equal(fast.count, slow.count)
    assert fast.count.dtype == np.int64 and fast.count.sum() == len(xyz)
    assert np.array_equal(fast.xyz_sum, slow.xyz_sum) and np.array_equal(fast.attr_sum, slow.attr_sum)


def _assert_bitwise(a: VoxelSums, b: VoxelSums) -> None:
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.count, b.count)
    assert np.array_equal(a.xyz_sum, b.xyz_sum) and np.array_equal(a.attr_sum, b.attr_sum)


@pytest.mark.parametrize("threads", [1, 2, 3, 4])
@pytest.mark.parametrize("slab_cells", [voxel_grid.SLAB_CELLS, 64])
def test_grid_sums_are_bitwise_the_torch_sums_in_one_slab_and_in_many_on_any_threads(
    slab_cells: int, threads: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 64 cells per slab cuts the box into ~250 slabs of one x-slice each: exercises the copy by slab.
    # Threads split points, slabs and voxels; each voxel must still be summed in input order.
    monkeypatch.setattr(voxel_grid, "SLAB_CELLS", slab_cells)
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-5, 5, (30_001, 3)) * np.array([10.0, 1.0, 0.3]) + np.array([1e3, -2e3, 0.0])
    xyz[::7] = xyz[3]  # one voxel holds points of every share
    attrs = rng.uniform(0, 1, (30_001, 6))
    grid = voxel_sums(xyz, attrs, 0.2, threads=threads)
    assert grid.count.sum() == len(xyz) and np.all(np.diff(grid.keys) > 0)
    _assert_bitwise(grid, voxel_sums_torch(cell_keys(xyz, 0.2)[1], xyz, attrs))


def test_grid_refuses_a_negative_or_absurd_thread_count() -> None:
    for bad in (-1, voxel_grid.MAX_THREADS + 1, 10**6):
        with pytest.raises(InvalidArgument, match="threads"):
            voxel_sums(np.zeros((3, 3)), np.zeros((3, 1)), 0.2, threads=bad)
        with pytest.raises(InvalidArgument, match="threads"):
            voxel_grid.set_default_threads(bad)
    assert voxel_grid.default_threads() >= 1  # nothing changed


def test_grid_keeps_the_origin_float32_input_and_no_attributes() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 3, (4000, 3)).astype(np.float32)
    origin = np.array([0.05, -0.1, 0.03])
    grid = voxel_sums(xyz, np.zeros((4000, 0)), 0.25, origin)
    as64 = xyz.astype(np.float64)
    _assert_bitwise(grid, voxel_sums_torch(cell_keys(as64, 0.25, origin)[1], as64, np.zeros((4000, 0))))
    empty = voxel_sums(np.zeros((0, 3)), np.zeros((0, 2)), 0.2)
    assert empty.keys.shape == (0,) and empty.attr_sum.shape == (0, 2)


def test_a_box_too_wide_for_a_grid_is_pooled_by_sorting_with_the_same_result(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(6)
    xyz = rng.uniform(0, 20, (5000, 3))
    attrs = rng.uniform(0, 1, (5000, 2))
    expected = voxel_sums(xyz, attrs, 0.2)
    called: list[int] = []
    monkeypatch.setattr(voxel_grid, "MAX_PLANE_CELLS", 10)
    monkeypatch.setattr(voxel_grid, "grid_sums", lambda *a: called.append(1))
    _assert_bitwise(voxel_sums(xyz, attrs, 0.2), expected)
    assert not called


@pytest.mark.parametrize(
    ("bad", "message"), [(np.nan, "not finite"), (np.inf, "not finite"), (3e5, "span more than")]
)
def test_grid_refuses_a_point_it_cannot_key(bad: float, message: str) -> None:
    xyz = np.zeros((10, 3))
    xyz[7, 1] = bad
    with pytest.raises(InvalidArgument, match=message):
        voxel_sums(xyz, np.zeros((10, 1)), 0.2)


@pytest.mark.parametrize("n", [1, 1023, 1024, 1025, 3001])
def test_point_cells_are_the_floor_of_the_offset_over_the_size_at_any_length(n: int) -> None:
    # Blocks of 1024 points: a tail shorter than a block, exactly one, one past it; points on cell edges.
    rng = np.random.default_rng(n)
    xyz = np.round(rng.uniform(-3, 3, (n, 3)), 1)
    origin = np.array([0.1, -0.2, 0.05])
    cells, lo, shape = voxel_grid.point_cells(xyz, 0.2, origin, 1 << 20)
    expected = np.floor((xyz - origin) / 0.2).astype(np.int64)
    assert np.array_equal(cells, expected)
    assert np.array_equal(lo, expected.min(axis=0)) and np.array_equal(shape, np.ptp(expected, axis=0) + 1)


def test_one_slab_far_from_the_origin_keys_every_point_as_sorting_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Cells near 5e5 on x times a 5000-cell y axis overflow 32 bits before the box corner is subtracted.
    monkeypatch.setattr(voxel_grid, "SLAB_CELLS", 1 << 18)  # the 5 x 5000 x 10 box in one slab
    rng = np.random.default_rng(7)
    xyz = rng.uniform(0, 1, (20_000, 3)) * np.array([0.9, 1000.0, 2.0]) + np.array([1e5, -1e5, 5e3])
    attrs = rng.uniform(0, 1, (20_000, 2))
    _cells, _lo, shape = voxel_grid.point_cells(xyz, 0.2, np.zeros(3), 1 << 20)
    assert -(-int(shape[0]) // voxel_grid.slab_width(shape)) == 1  # one slab
    _assert_bitwise(voxel_sums(xyz, attrs, 0.2), voxel_sums_torch(cell_keys(xyz, 0.2)[1], xyz, attrs))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_child_forked_after_a_call_pools_on_its_own_threads() -> None:
    # The parent's thread pool does not survive a fork; the child must not wait on its dead threads.
    rng = np.random.default_rng(8)
    xyz, attrs = rng.uniform(0, 5, (5000, 3)), rng.uniform(0, 1, (5000, 2))
    expected = voxel_sums(xyz, attrs, 0.2, threads=2)
    context = multiprocessing.get_context("fork")
    with context.Pool(1) as pool:
        keys = pool.apply_async(_pooled_keys, (xyz, attrs)).get(timeout=60)
    assert np.array_equal(keys, expected.keys)


def _pooled_keys(xyz: np.ndarray, attrs: np.ndarray) -> np.ndarray:
    return voxel_sums(xyz, attrs, 0.2, threads=2).keys


def test_the_process_threads_set_torch_and_the_grid_and_refuse_a_negative_count() -> None:
    import torch

    from priormap.cpus import available_cpus
    from priormap_mapbuilder.threads import configure_threads

    before = torch.get_num_threads()
    try:
        assert (
            configure_threads(1) == 1 and torch.get_num_threads() == 1 and voxel_grid.default_threads() == 1
        )
        assert configure_threads(0) == available_cpus() == voxel_grid.default_threads()
        with pytest.raises(InvalidArgument, match="threads"):
            configure_threads(-2)
    finally:
        torch.set_num_threads(before)
        voxel_grid.set_default_threads(0)
