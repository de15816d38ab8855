"""`priormap ablation`: train and evaluate the paper's ablation rows on a synthetic world (resumable)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `ablation` command."""
    from priormap_apps.ablation.config import PRESETS, ROWS
    from priormap_apps.cli.train import add_settings_argument

    p = subparsers.add_parser(
        "ablation",
        help="train and evaluate the ablation rows (no prior, geometry, semantic, top-2 layers, oracle)",
    )
    p.add_argument("--world", type=Path, required=True, help="world directory (generated when absent)")
    p.add_argument("--out", type=Path, required=True, help="stores, runs, predictions and results")
    p.add_argument("--preset", choices=sorted(PRESETS), default="miniature", help="budget and world size")
    p.add_argument(
        "--model",
        default=None,
        help="perception preset of every row, without a variant (default tiny; tiny-fine: a 64x64 BEV)",
    )
    p.add_argument("--steps", type=int, default=None, help="override the preset's training steps per row")
    p.add_argument("--lr", type=float, default=None, help="override the preset's peak learning rate")
    p.add_argument("--rows", nargs="+", choices=list(ROWS), default=None, help="rows to run (table order)")
    p.add_argument("--seed", type=int, default=None, help="training seed of all rows (default: the preset's)")
    p.add_argument(
        "--segment",
        type=int,
        default=None,
        help="training streams walk shuffled pieces of this many samples of a log (0: whole logs; "
        "default: the preset's, 4 for small, 0 for the others)",
    )
    p.add_argument(
        "--ranks",
        type=int,
        default=None,
        help="training processes per row (DDP on this machine; each takes its share of the batch; "
        "a gain only with more cores than ranks) (default: 1)",
    )
    p.add_argument(
        "--stores",
        type=Path,
        default=None,
        help="prior stores to read (and complete) instead of OUT/stores, e.g. another seed's run's",
    )
    p.add_argument(
        "--dinov3-weights",
        type=Path,
        default=None,
        help="local DINOv3 ViT-S/16 directory: adds the dinov3 row",
    )
    p.add_argument("--sweep-planes", type=int, default=None, help="plane-sweep depth planes of the stores")
    p.add_argument(
        "--sweep-offsets", type=int, nargs="+", default=None, help="plane-sweep same-camera source offsets"
    )
    p.add_argument(
        "--sweep-cross-camera", action="store_true", default=None, help="also match overlapping cameras"
    )
    p.add_argument(
        "--num-logs", type=int, default=None, help="traversals in the world (default: the preset's)"
    )
    p.add_argument(
        "--num-val-logs", type=int, default=None, help="the last logs, held out (default: the preset's)"
    )
    p.add_argument(
        "--stores-only",
        action="store_true",
        help="stop once the world and the rows' prior stores are built (before any training)",
    )
    add_settings_argument(p)
    p.set_defaults(run=run)
    _register_seeds(subparsers)


def _register_seeds(subparsers: Any) -> None:
    """Add the `ablation-seeds` command."""
    seeds = subparsers.add_parser(
        "ablation-seeds",
        help="read finished ablation runs that differ only in their seed: per-seed and paired differences",
        description="Line up the results.json of several `priormap ablation` runs that share every setting "
        "but the training seed (and may run different rows). Writes seeds.md, seeds.json and seeds.png: "
        "each row's scores per seed, with and without its prior, and its differences to the camera-only row "
        "of the same seed.",
    )
    seeds.add_argument("runs", type=Path, nargs="+", help="ablation --out directories, one per seed")
    seeds.add_argument("--out", type=Path, required=True, help="where seeds.md, .json, .png go")
    seeds.add_argument(
        "--bootstrap",
        type=int,
        default=0,
        metavar="B",
        help="B paired block-bootstrap resamples of each seed's held-out samples (0: none); needs --world",
    )
    seeds.add_argument("--world", type=Path, help="the runs' world (ground truth for --bootstrap)")
    seeds.add_argument(
        "--block", type=int, default=5, help="bootstrap: consecutive samples of one log per block"
    )
    seeds.set_defaults(run=run_seeds)


def run(args: argparse.Namespace) -> int:
    """Run or resume the ablation and print the main table."""
    from priormap_apps.ablation.config import preset
    from priormap_apps.ablation.run import run_ablation

    config = preset(
        args.preset,
        steps=args.steps,
        rows=tuple(args.rows) if args.rows else None,
        dinov3_weights=args.dinov3_weights,
        seed=args.seed,
        model=args.model,
        model_settings=tuple(args.overrides),
        planes=args.sweep_planes,
        sweep_offsets=None if args.sweep_offsets is None else tuple(args.sweep_offsets),
        sweep_cross_camera=args.sweep_cross_camera,
        num_logs=args.num_logs,
        val_logs=args.num_val_logs,
        lr=args.lr,
        segment=args.segment,
        ranks=args.ranks,
    )
    if args.stores_only:
        run_ablation(config, args.world, args.out, stores=args.stores, stores_only=True)
        return 0
    run_ablation(config, args.world, args.out, stores=args.stores)
    print((args.out / "results.md").read_text())  # CLI output
    return 0


def run_seeds(args: argparse.Namespace) -> int:
    """Summarise the runs over their seeds and print the tables."""
    from priormap_apps.ablation.seeds_report import write_summary
    from priormap_apps.evaluation.bootstrap import BootstrapSettings

    bootstrap = BootstrapSettings(resamples=args.bootstrap, block=args.block) if args.bootstrap else None
    write_summary(args.runs, args.out, world=args.world, bootstrap=bootstrap)
    print((args.out / "seeds.md").read_text())  # CLI output
    return 0
