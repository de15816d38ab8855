"""`train_argv` writes the `priormap train` command line of a `TrainRun` (the ablation's ranks run it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from priormap_apps.cli.main import build_parser
from priormap_apps.cli.train import train_argv, train_run
from priormap_perception.train.run import TrainRun


def parsed(argv: list[str]) -> TrainRun:
    run: TrainRun = train_run(build_parser().parse_args(["train", *argv]))
    return run


def test_every_field_survives_the_command_line() -> None:
    run = TrainRun(
        data=Path("/d"),
        out=Path("/o"),
        config="small:geometry",
        image_hw=(64, 96),
        overrides=("fpn.unit_scale=true", "mapping.decoder.num_layers=6"),
        split="val",
        logs=("a", "b"),
        store=Path("/s"),
        largest_k=2,
        depth_cache=Path("/c"),
        steps=7,
        batch_size=3,
        lr=1.5e-3,
        warmup_steps=4,
        grad_clip=0.0,
        amp="off",
        interval=2,
        backbone_checkpoint="/b.pt",
        backbone_lr_mult=0.25,
        anchors="default",
        resume="auto",
        checkpoint_every=0,
        log_every=3,
        seed=5,
        deterministic=True,
        segment=4,
        min_box_points=0,
        augment=False,
        grid_mask=False,
        threads=2,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    assert parsed(train_argv(run)) == run


def test_defaults_survive_too() -> None:
    run = TrainRun(data=Path("d"), out=Path("o"))
    assert parsed(train_argv(run)) == run
    flipped = dataclasses.replace(run, deterministic=False, augment=True, progress=True)
    assert "--no-augment" not in train_argv(flipped) and "--deterministic" not in train_argv(flipped)
