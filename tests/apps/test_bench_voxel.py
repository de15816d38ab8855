from __future__ import annotations

import numpy as np
import pytest

from priormap_apps.bench import voxel_pooling
from priormap_mapbuilder.voxel import cell_keys


def test_the_surface_input_holds_32_points_in_every_voxel_in_both_orders() -> None:
    swept, _ = voxel_pooling.make_input("surface", 20_000)
    shuffled, _ = voxel_pooling.make_input("surface-shuffled", 20_000)
    for xyz in (swept, shuffled):
        _, counts = np.unique(cell_keys(xyz, voxel_pooling.VOXEL_M)[1], return_counts=True)
        assert set(counts.tolist()) == {voxel_pooling.POINTS_PER_SURFACE_VOXEL}
    assert np.array_equal(np.sort(swept, axis=0), np.sort(shuffled, axis=0))
    assert not np.array_equal(swept, shuffled)
    with pytest.raises(ValueError, match="known: sparse"):
        voxel_pooling.make_input("lidar", 10)


def test_measure_reports_equal_paths_and_the_table_prints_every_input() -> None:
    rows = [voxel_pooling.measure(kind, 3000, repeats=1) for kind in voxel_pooling.INPUTS]
    for row in rows:
        assert row["grid_bitwise_torch"] is True
        assert row["grid_max_error"] < 1e-12 and row["torch_max_error"] < 1e-12
        assert row["grid_s"] > 0 and row["voxels"] > 0 and row["spconv_s"] > 0
    lines = voxel_pooling.table(rows)
    assert len(lines) == 1 + len(rows) and all(kind in "".join(lines) for kind in voxel_pooling.INPUTS)
