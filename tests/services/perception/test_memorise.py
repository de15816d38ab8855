"""A correct DETR-style model memorises a few samples: train, predict and evaluate on the same samples.

The fast version of the memorisation check (`docs/results.md`, "Memorisation"): with augmentation and
grid masking off, the camera-only `tiny` model trains on four samples of two synthetic drives and is scored
on those same samples by the real evaluators (av2 for boxes, the StreamMapNet protocol for the map).
A model whose targets, frames or decoding were misaligned stays near zero here however long it trains.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from priormap_apps.cli.main import main
from priormap_apps.world.generate import WorldConfig, generate_world

WORLD = WorldConfig(seed=7, num_logs=3, num_frames=6, width_px=96, val_logs=1)
STEPS = 150


@pytest.mark.timeout(1500)  # minutes of CPU training; the suite's default is tight on a loaded machine
def test_the_camera_only_model_memorises_four_samples(tmp_path: Path) -> None:
    world = tmp_path / "world"
    generate_world(WORLD, world)
    common = ["--data", str(world), "--split", "train", "--interval", "3"]
    train = ["train", "--config", "tiny:no-prior", *common, "--steps", str(STEPS), "--warmup-steps", "15"]
    train += ["--lr", "2e-3", "--batch-size", "2", "--num-workers", "1", "--no-augment", "--no-grid-mask"]
    assert main([*train, "--no-progress", "--log-every", "50", "--out", str(tmp_path / "run")]) == 0
    predictions = tmp_path / "pred"
    checkpoint = tmp_path / "run" / "last.pt"
    assert main(["predict", "--checkpoint", str(checkpoint), *common, "--out", str(predictions)]) == 0
    report = tmp_path / "eval"
    assert (
        main(["eval", "--predictions", str(predictions), *common[:4], "--bev", "0", "--out", str(report)])
        == 0
    )
    metrics = json.loads((report / "metrics.json").read_text())
    result = metrics["results"][0]
    assert metrics["num_samples"] == 4
    assert result["detection"]["mAP"] >= DET_FLOOR, result["detection"]
    assert result["mapping"]["mAP"] >= MAP_FLOOR, result["mapping"]


# Measured: det mAP 0.80 (CDS 0.56), map mAP 0.70 after these 150 steps (0.39 / 0.41 after 100; 0.79 / 0.82
# after 300); an untrained model scores 0.
DET_FLOOR = 0.5
MAP_FLOOR = 0.5
