"""`priormap predict`: run a trained checkpoint over a split offline, in the evaluators' format."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `predict` command."""
    p = subparsers.add_parser(
        "predict",
        help="run a checkpoint over a split in process (no services) and write predictions for `eval`",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="a `priormap train` checkpoint (last.pt)")
    p.add_argument("--data", type=Path, required=True, help="dataset root holding split directories")
    p.add_argument("--split", default="val", help="split directory under --data")
    p.add_argument("--logs", nargs="+", default=None, help="only these logs of the split (default: all)")
    p.add_argument("--store", type=Path, default=None, help="local map store for the prior (omit: none)")
    p.add_argument("--largest-k", type=int, default=0, help="query the k largest layers per tile (0: all)")
    p.add_argument("--interval", type=int, default=5, help="every n-th LiDAR sweep (5: 2 Hz)")
    p.add_argument("--out", type=Path, required=True, help="predictions directory to create")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument(
        "--quality-power",
        type=float,
        default=1.0,
        help="box score = class probability x centerness ** power (1: SparseDrive, 0: class only)",
    )
    p.add_argument(
        "--nms-radius",
        type=float,
        default=0.0,
        help="drop a box within this BEV distance (m) of a better box of its class (0: off, as SparseDrive)",
    )
    p.add_argument(
        "--nms-size-scale",
        type=float,
        default=0.0,
        help="widen a box's suppression radius to this x half its larger BEV extent (0: off)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Check the arguments before loading anything, then predict."""
    from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
    from priormap_perception.model.decode import BoxDecoding

    if not args.checkpoint.is_file():
        raise NotFound("checkpoint", f"no checkpoint at {args.checkpoint}")
    if not (args.data / args.split).is_dir():
        raise NotFound("data", f"no split directory {args.data / args.split}")
    if args.store is not None and not args.store.is_dir():
        raise NotFound("store", f"no map store at {args.store}")
    if args.largest_k < 0 or args.interval <= 0:
        raise InvalidArgument("interval", "--largest-k must be >= 0 and --interval > 0")
    decoding = BoxDecoding(args.quality_power, args.nms_radius, args.nms_size_scale)  # checked here
    if args.out.exists() and not args.force:
        raise FailedPrecondition("out", f"{args.out} exists (pass --force to replace it)")

    from priormap.ablation.predict import predict_row

    prior = "none"
    if args.store is not None:
        policy = f"largest {args.largest_k} per tile" if args.largest_k else "all layers"
        prior = f"store {args.store.name}, {policy}"
    summary = predict_row(
        args.checkpoint,
        args.data,
        args.out,
        row=args.checkpoint.parent.name or "predict",
        prior=prior,
        store=args.store,
        largest_k=args.largest_k,
        interval=args.interval,
        split=args.split,
        log_ids=args.logs,
        decoding=decoding,
    )
    print(f"{summary.samples} samples in {summary.seconds:.1f} s -> {args.out}")  # CLI output
    return 0
