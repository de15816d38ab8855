"""Plane-sweep stereo recovers the synthetic world's depth from images and poses alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from priormap_mapbuilder.drive import Drive, DriveConfig
from priormap_mapbuilder.reconstruction.oracle import read_synthetic_depth
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepBackend, PlaneSweepConfig


def test_planesweep_depth_error_on_confident_pixels(log_dirs: list[Path]) -> None:
    drive = Drive(
        log_dirs[0],
        DriveConfig(cameras=("ring_side_left", "ring_front_left"), frames_per_chunk=3, max_frames=3),
    )
    backend = PlaneSweepBackend(PlaneSweepConfig(num_planes=96))
    chunk = next(drive.chunks())
    recon = backend.reconstruct(chunk)
    errors, covered, total, random_errors = [], 0, 0, []
    rng = np.random.default_rng(0)
    for view, points, conf in zip(chunk.views, recon.local_points_m, recon.confidence, strict=True):
        gt = read_synthetic_depth(view)
        near = (gt > 0) & (gt <= 30.0)
        kept = near & (conf >= 0.5)
        errors.append(np.abs(points[..., 2][kept] - gt[kept]) / gt[kept])
        guess = rng.uniform(1.0, 30.0, gt.shape)
        random_errors.append(np.abs(guess[near] - gt[near]) / gt[near])
        covered += int(kept.sum())
        total += int(near.sum())
        assert conf.min() >= 0 and conf.max() <= 1
    err = float(np.median(np.concatenate(errors)))
    assert covered / total > 0.1  # a useful share of the pixels is confident
    # At 64 px (f = 53 px) one pixel of disparity is ~20 % of depth at 15 m; the 10 % goal is
    # measured at usable resolutions by `priormap bench mapbuilder`.
    assert err <= 0.15, err
    assert float(np.median(np.concatenate(random_errors))) > 5 * err  # far better than guessing


def test_bench_reports_the_depth_error_of_each_filter_stage(tmp_path: Path) -> None:
    import argparse

    from priormap_apps.bench import mapbuilder as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "bench.json"
    small = ["--frames", "3", "--width", "64", "--planes", "32", "--voxel-points", "1000"]
    cameras = ["--cameras", "ring_front_left", "ring_side_left", "ring_front_center"]
    args = parser.parse_args([*small, *cameras, "--json", str(out)])
    assert bench.run(args) == 0
    error = json.loads(out.read_text())["planesweep"]["depth_error"]
    stages = [error[name] for name in ("all", "confident", "consistent")]
    assert stages[0]["fraction"] == 1.0
    assert 1.0 >= stages[1]["fraction"] >= stages[2]["fraction"] > 0.0
    # the stored points (confident and consistent) are the most accurate ones
    assert stages[2]["within_10pct"] > stages[1]["within_10pct"] > stages[0]["within_10pct"]
    assert stages[2]["median_abs_rel"] < stages[0]["median_abs_rel"]
