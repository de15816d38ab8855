"""`priormap predict` and `priormap decode-sweep`: a trained checkpoint over a split, offline.

`predict` writes predictions in the evaluators' format; `decode-sweep` scores the same checkpoint under
several box decodings side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from priormap_perception.prior import PatchOptions


def _inputs(p: argparse.ArgumentParser) -> None:
    """The arguments that say what to run on."""
    p.add_argument("--checkpoint", type=Path, required=True, help="a `priormap train` checkpoint (last.pt)")
    p.add_argument("--data", type=Path, required=True, help="dataset root holding split directories")
    p.add_argument("--split", default="val", help="split directory under --data")
    p.add_argument("--logs", nargs="+", default=None, help="only these logs of the split (default: all)")
    p.add_argument("--store", type=Path, default=None, help="local map store for the prior (omit: none)")
    p.add_argument("--largest-k", type=int, default=0, help="query the k largest layers per tile (0: all)")
    p.add_argument("--interval", type=int, default=5, help="every n-th LiDAR sweep (5: 2 Hz)")


POWER_HELP = "box score = class probability x centerness ** power (1: SparseDrive, 0: class only)"
RADIUS_HELP = "drop a box within this BEV distance (m) of a better box of its class (0: off, as SparseDrive)"
SCALE_HELP = "widen a box's suppression radius to this x half its larger BEV extent (0: off)"
BOXES_HELP = "(anchor, class) pairs kept per sample before suppression (0: the model's num_output)"
FUSE_HELP = "with suppression, move a kept box this far (0-1) to the mean centre of the boxes it suppressed"
VOTE_HELP = "with suppression, let the boxes a kept box suppressed raise its score (0-1; 1: a noisy-or)"


def register(subparsers: Any) -> None:
    """Add the `predict` and `decode-sweep` commands."""
    p = subparsers.add_parser(
        "predict",
        help="run a checkpoint over a split in process (no services) and write predictions for `eval`",
    )
    _inputs(p)
    p.add_argument("--out", type=Path, required=True, help="predictions directory to create")
    p.add_argument(
        "--merge-voxel-m",
        type=float,
        default=0.0,
        help="merge every prior patch into voxels of this edge before the model reads it (0: as stored)",
    )
    p.add_argument(
        "--keep-contradicted",
        action="store_true",
        help="also read prior points a later drive contradicted (the stale prior; default: dropped)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--quality-power", type=float, default=1.0, help=POWER_HELP)
    p.add_argument("--nms-radius", type=float, default=0.0, help=RADIUS_HELP)
    p.add_argument("--nms-size-scale", type=float, default=0.0, help=SCALE_HELP)
    p.add_argument("--max-boxes", type=int, default=0, help=BOXES_HELP)
    p.add_argument("--fuse-centers", type=float, default=0.0, help=FUSE_HELP)
    p.add_argument("--vote", type=float, default=0.0, help=VOTE_HELP)
    p.add_argument(
        "--no-temporal",
        action="store_true",
        help="run every sample alone, without the instance memory of the samples before it in its log",
    )
    p.set_defaults(run=run)

    s = subparsers.add_parser(
        "decode-sweep",
        help="score one checkpoint under every box decoding of a grid (table, plot, eval report)",
    )
    _inputs(s)
    s.add_argument("--out", type=Path, required=True, help="sweep directory (resumes what it holds)")
    s.add_argument("--quality-power", type=float, nargs="+", default=[1.0], help=POWER_HELP)
    s.add_argument("--nms-radius", type=float, nargs="+", default=[0.0, 1.0, 2.0, 4.0], help=RADIUS_HELP)
    s.add_argument("--nms-size-scale", type=float, nargs="+", default=[0.0], help=SCALE_HELP)
    s.add_argument("--max-boxes", type=int, nargs="+", default=[0], help=BOXES_HELP)
    s.add_argument("--fuse-centers", type=float, nargs="+", default=[0.0], help=FUSE_HELP)
    s.add_argument("--vote", type=float, nargs="+", default=[0.0], help=VOTE_HELP)
    s.set_defaults(run=run_sweep)


def _check_inputs(args: argparse.Namespace) -> str:
    """Refuse missing inputs before loading anything; returns the prior's description."""
    from priormap.errors import InvalidArgument, NotFound
    from priormap_perception.prior import PLAIN_PATCH

    if not args.checkpoint.is_file():
        raise NotFound("checkpoint", f"no checkpoint at {args.checkpoint}")
    if not (args.data / args.split).is_dir():
        raise NotFound("data", f"no split directory {args.data / args.split}")
    if args.store is not None and not args.store.is_dir():
        raise NotFound("store", f"no map store at {args.store}")
    if args.largest_k < 0 or args.interval <= 0:
        raise InvalidArgument("interval", "--largest-k must be >= 0 and --interval > 0")
    options = patch_options(args)
    if options != PLAIN_PATCH and args.store is None:
        raise InvalidArgument("store", "--merge-voxel-m and --keep-contradicted need --store")
    if args.store is None:
        return "none"
    policy = f"largest {args.largest_k} per tile" if args.largest_k else "all layers"
    described = options.describe()
    return f"store {args.store.name}, {policy}" + (f", {described}" if described else "")


def patch_options(args: argparse.Namespace) -> PatchOptions:
    """The patch options of `predict` (decode-sweep reads patches as stored)."""
    from priormap_perception.prior import PatchOptions

    return PatchOptions(getattr(args, "merge_voxel_m", 0.0), getattr(args, "keep_contradicted", False))


def run(args: argparse.Namespace) -> int:
    """Check the arguments before loading anything, then predict."""
    from priormap.errors import FailedPrecondition
    from priormap_perception.model.decode import BoxDecoding

    prior = _check_inputs(args)
    decoding = BoxDecoding(
        args.quality_power, args.nms_radius, args.nms_size_scale, args.max_boxes, args.fuse_centers, args.vote
    )
    if args.out.exists() and not args.force:
        raise FailedPrecondition("out", f"{args.out} exists (pass --force to replace it)")

    from priormap_apps.ablation.predict import predict_row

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
        patch_options=patch_options(args),
        temporal=not args.no_temporal,
    )
    print(f"{summary.samples} samples in {summary.seconds:.1f} s -> {args.out}")  # CLI output
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    """Check the grid and inputs, then predict and score every decoding."""
    from priormap_apps.ablation.decoding import decoding_grid, sweep_decodings

    _check_inputs(args)
    axes = (args.quality_power, args.nms_radius, args.nms_size_scale, args.max_boxes, args.fuse_centers)
    grid = decoding_grid(*axes, args.vote)
    rows = sweep_decodings(
        args.checkpoint,
        args.data,
        args.out,
        grid,
        split=args.split,
        log_ids=args.logs,
        interval=args.interval,
        store=args.store,
        largest_k=args.largest_k,
        say=lambda line: print(f"[decode-sweep] {line}", flush=True),
    )
    print((args.out / "decoding.md").read_text(), end="")  # CLI output
    return 0 if rows else 1
