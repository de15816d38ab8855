"""`priormap probe`: check that the box head learns to localise from the images (fresh painted frames)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `probe` command."""
    p = subparsers.add_parser(
        "probe",
        help="train a fresh model on never-repeating frames of painted cars and report how well it localises",
    )
    p.add_argument("--config", default="tiny:no-prior", help="model preset (its cameras and image size)")
    p.add_argument("--steps", type=int, default=400, help="training steps, one fresh batch each")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--boxes", type=int, default=6, help="cars per frame")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="directory for metrics.csv, last.pt and probe.json")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Build the model, train and score it, print the residual table."""
    import dataclasses
    import json

    from priormap_perception.model.config import preset
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.train.probe import ProbeConfig, run_probe

    probe = ProbeConfig(
        steps=args.steps, batch_size=args.batch_size, boxes_per_frame=args.boxes, lr=args.lr, seed=args.seed
    )
    config = preset(args.config)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    report = run_probe(PerceptionModel(config), probe, args.out)
    text = (
        f"# Localisation probe: {config.name}, {report.steps} steps, {report.seconds:.0f} s\n\n"
        "Mean |box - target| of the denoising queries on held-out frames, per encoded dimension:\n\n"
        f"{report.to_markdown()}\n"
    )
    print(text)  # CLI output
    if args.out is not None:
        (args.out / "probe.md").write_text(text)
        payload = {"config": config.name, "probe": dataclasses.asdict(probe), **dataclasses.asdict(report)}
        (args.out / "probe.json").write_text(json.dumps(payload, indent=1))
    return 0
