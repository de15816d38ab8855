"""Fleet replay of a synthetic log through real map-tile and perception processes."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from priormap_apps.replay import VehicleRun, frames_of_log, replay, write_predictions
from tests.support.procs import maptile_process, start_perception, stop_process


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay-world")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "priormap_apps.cli.main",
            "world",
            "generate",
            "--out",
            str(root / "w"),
            "--seed",
            "5",
            "--num-logs",
            "2",
            "--frames",
            "10",
            "--width",
            "96",
            "--height",
            "64",
            "--num-val-logs",
            "1",
            "--workers",
            "1",
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return root / "w"


def test_replay_writes_predictions_for_every_frame(world, tmp_path):
    from priormap_apps.evaluation.predictions import read_predictions
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "tiny.pt", PerceptionModel(preset("tiny")))
    log_id = sorted(p.name for p in (world / "val").iterdir())[0]
    frames = frames_of_log(world, "val", log_id, interval=2)
    assert len(frames) == 5 and all(len(f.cameras) == 7 for f in frames)
    with maptile_process(tmp_path / "map.zarr", tmp_path, zenoh=False) as maptile:
        perception = start_perception(checkpoint, maptile.grpc_target, tmp_path)
        try:
            runs = [VehicleRun(f"v{i}", frames) for i in range(2)]
            report = replay(perception.grpc_target, runs, rate_hz=0)
        finally:
            stop_process(perception.proc)
    assert report.errors == 0 and report.frames == 10 and report.vehicles == 2
    assert report.server_model_ms > 0 and report.frames_per_s > 0
    # The map is empty: every frame is answered camera-only and says why.
    assert all(r.prior_status in ("no_coverage",) for run in runs for r in run.results)
    out = write_predictions(runs, tmp_path / "pred", model="tiny-random", prior="none", split="val")
    predictions = read_predictions(out)
    assert set(predictions.sample_ids()) == {(log_id, f.timestamp_ns) for f in frames}
