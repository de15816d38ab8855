"""Multi-view depth consistency: exact depth is confirmed, corrupted depth is not, and plane-sweep gains."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap_mapbuilder.consistency import ConsistencyConfig, confirming_views, neighbours
from priormap_mapbuilder.drive import Chunk, Drive, DriveConfig
from priormap_mapbuilder.features.none import NoFeatures
from priormap_mapbuilder.pipeline import BuildConfig, TraversalBuilder
from priormap_mapbuilder.reconstruction.base import Reconstruction
from priormap_mapbuilder.reconstruction.oracle import OracleBackend, OracleConfig, read_synthetic_depth
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepBackend, PlaneSweepConfig
from tests.services.mapbuilder.conftest import CAMS

MIDDLE = 1 * len(CAMS)  # ring_front_left at the chunk's second timestamp: neighbours on both sides


def _chunk(log_dir: Path) -> Chunk:
    return next(Drive(log_dir, DriveConfig(cameras=CAMS, frames_per_chunk=3, max_frames=3)).chunks())


def _scaled(recon: Reconstruction, view: int, factor: float, rows: slice, cols: slice) -> Reconstruction:
    points = list(recon.local_points_m)
    damaged = points[view].copy()
    damaged[rows, cols] *= factor
    points[view] = damaged
    return replace(recon, local_points_m=tuple(points))


def test_neighbours_are_nearby_times_and_overlapping_cameras(log_dirs: list[Path]) -> None:
    chunk = _chunk(log_dirs[0])
    near = neighbours(chunk, MIDDLE, ConsistencyConfig(max_dt=1))
    assert MIDDLE not in near
    assert {j // len(CAMS) for j in near} == {0, 1, 2}
    assert {0, 2 * len(CAMS)} <= set(near)  # the same camera one timestamp before and after
    # ring_side_left looks 90 degrees away from ring_front_left... but front_right does not overlap at 65
    same_time = {j % len(CAMS) for j in near if j // len(CAMS) == 1}
    assert 2 not in same_time
    assert neighbours(chunk, MIDDLE, ConsistencyConfig(max_dt=0, max_axis_angle_deg=1.0)) == []


def test_exact_depth_is_confirmed_and_a_corrupted_patch_is_not(log_dirs: list[Path]) -> None:
    chunk = _chunk(log_dirs[0])
    recon = OracleBackend().reconstruct(chunk)
    config = ConsistencyConfig()
    counts = confirming_views(chunk, recon, 1.0, config)
    valid = read_synthetic_depth(chunk.views[MIDDLE]) > 0
    assert np.mean(counts[MIDDLE][valid] >= 1) > 0.8

    h, w = chunk.views[MIDDLE].size_hw
    rows, cols = slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4)
    damaged = confirming_views(chunk, _scaled(recon, MIDDLE, 1.3, rows, cols), 1.0, config)
    block = np.zeros((h, w), bool)
    block[rows, cols] = True
    assert np.mean(damaged[MIDDLE][block & valid] >= 1) < 0.05
    np.testing.assert_array_equal(damaged[MIDDLE][~block], counts[MIDDLE][~block])


def test_the_metric_scale_is_applied_before_checking(log_dirs: list[Path]) -> None:
    chunk = _chunk(log_dirs[0])
    config = ConsistencyConfig()
    metric = confirming_views(chunk, OracleBackend().reconstruct(chunk), 1.0, config)
    scaled = OracleBackend(OracleConfig(scale=4.0)).reconstruct(chunk)
    aligned = confirming_views(chunk, scaled, 4.0, config)
    unaligned = confirming_views(chunk, scaled, 1.0, config)
    valid = read_synthetic_depth(chunk.views[MIDDLE]) > 0
    assert np.mean(aligned[MIDDLE][valid] == metric[MIDDLE][valid]) > 0.99
    assert np.mean(unaligned[MIDDLE][valid] == metric[MIDDLE][valid]) < 0.8


class _Damaging:
    """The oracle with one view's depth scaled by 1.5: points the other views cannot confirm."""

    name = "damaged-oracle"

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        recon = OracleBackend().reconstruct(chunk)
        return _scaled(recon, MIDDLE, 1.5, slice(None), slice(None))


def test_the_pipeline_drops_unconfirmed_points_only_when_asked(log_dirs: list[Path]) -> None:
    drive = Drive(log_dirs[0], DriveConfig(cameras=CAMS, frames_per_chunk=3, max_frames=3))
    checked = TraversalBuilder(_Damaging(), NoFeatures()).build(drive).counts
    unchecked = (
        TraversalBuilder(_Damaging(), NoFeatures(), BuildConfig(consistency=ConsistencyConfig(min_views=0)))
        .build(drive)
        .counts
    )
    assert unchecked.kept_consistent == unchecked.kept_confidence
    assert checked.kept_confidence == unchecked.kept_confidence
    view_pixels = int(np.prod(drive_view_hw(drive)))
    # the damaged view's pixels go (and little else: the exact views confirm each other)
    lost = checked.kept_confidence - checked.kept_consistent
    assert 0.8 * view_pixels < lost < 0.3 * checked.kept_confidence
    assert checked.kept_consistent >= checked.kept_range >= checked.kept_dynamic > 0


def drive_view_hw(drive: Drive) -> tuple[int, int]:
    return next(drive.chunks()).views[MIDDLE].size_hw


def test_plane_sweep_points_that_pass_are_more_accurate(log_dirs: list[Path]) -> None:
    chunk = _chunk(log_dirs[0])
    recon = PlaneSweepBackend(PlaneSweepConfig(num_planes=32, temporal_offsets=(-1, 1))).reconstruct(chunk)
    counts = confirming_views(chunk, recon, 1.0, ConsistencyConfig())
    good_all = good_kept = n_all = n_kept = 0
    views = zip(chunk.views, recon.local_points_m, recon.confidence, counts, strict=True)
    for view, points, conf, count in views:
        gt = read_synthetic_depth(view)
        ok = (gt > 0) & (conf >= 0.5)
        good = np.abs(points[..., 2] - gt) <= 0.1 * gt
        n_all, good_all = n_all + ok.sum(), good_all + (good & ok).sum()
        kept = ok & (count >= 1)
        n_kept, good_kept = n_kept + kept.sum(), good_kept + (good & kept).sum()
    assert n_kept > 0.1 * n_all
    assert good_kept / n_kept > good_all / n_all + 0.15


@pytest.mark.parametrize(
    "kwargs",
    [{"min_views": -1}, {"rel_depth": 0.0}, {"rel_depth": 1.5}, {"max_dt": -1}, {"max_axis_angle_deg": 0}],
)
def test_bad_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidArgument):
        ConsistencyConfig(**kwargs)  # type: ignore[arg-type]
