"""`priormap train`: train the perception model on AV2-layout drives, with prior maps from other logs."""

from __future__ import annotations

import argparse
from typing import Any


def add_settings_argument(p: argparse.ArgumentParser) -> None:
    """`--set KEY=VALUE` (repeatable) into `args.overrides`, for `model.config_io.with_overrides`."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="replace one setting of the preset, e.g. fpn.unit_scale=true (repeatable; JSON values)",
    )


def register(subparsers: Any) -> None:
    """Add the `train` command."""
    p = subparsers.add_parser("train", help="train the perception model (camera + prior map BEV fusion)")
    # The groups in the order of `--help`.
    _add_model_flags(p)
    _add_data_flags(p)
    _add_schedule_flags(p)
    _add_initialisation_flags(p)
    _add_checkpoint_flags(p)
    _add_runtime_flags(p)
    p.set_defaults(run=run)

    e = subparsers.add_parser(
        "export-weights", help="write an inference-only copy of a checkpoint (no optimizer; float16 weights)"
    )
    e.add_argument("--checkpoint", required=True, help="a `priormap train` checkpoint (last.pt)")
    e.add_argument("--out", required=True, help="file to write")
    e.add_argument("--float32", action="store_true", help="keep float32 weights (default: float16)")
    e.set_defaults(run=run_export)


def _add_model_flags(p: argparse.ArgumentParser) -> None:
    """The model: preset or configuration file, input size, single settings."""
    p.add_argument(
        "--config",
        default="tiny",
        help="preset (paper, paper-16, tiny, tiny-fine, small; optionally :no-prior, :geometry or :full) "
        "or a configuration file (.yaml), e.g. the config.yaml written beside every checkpoint",
    )
    p.add_argument(
        "--image-hw",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="network input size instead of the preset's (multiples of 32; recorded in the checkpoint)",
    )
    add_settings_argument(p)


def _add_data_flags(p: argparse.ArgumentParser) -> None:
    """The training data: dataset, split, logs, the prior's store and the depth cache."""
    p.add_argument("--data", required=True, help="AV2-layout dataset root (holds split directories)")
    p.add_argument("--split", default="train", help="split directory to train on")
    p.add_argument(
        "--logs", nargs="+", default=None, help="train on these logs of the split only (default: all)"
    )
    p.add_argument("--store", default="", help="local map store of the prior (omit: train without a prior)")
    p.add_argument(
        "--depth-cache",
        default="",
        help="directory caching each sweep's LiDAR depth targets across epochs and runs, e.g. "
        "DATA/.cache/depth (omit: project the sweep at every read)",
    )
    p.add_argument(
        "--largest-k",
        type=int,
        default=0,
        help="query only the k largest layers per tile (0: all layers)",
    )


def _add_schedule_flags(p: argparse.ArgumentParser) -> None:
    """The output directory and the optimisation schedule: steps, batch, learning rate, precision."""
    p.add_argument("--out", default="runs/train", help="directory for checkpoints and metrics.csv")
    p.add_argument(
        "--steps", type=int, default=1000, help="optimizer steps in total (cosine schedule length)"
    )
    p.add_argument("--batch-size", type=int, default=1, help="samples per step and process")
    p.add_argument("--lr", type=float, default=2e-4, help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=500, help="linear warm-up steps")
    p.add_argument("--grad-clip", type=float, default=5.0, help="largest gradient norm (0: none)")
    p.add_argument(
        "--amp", choices=("auto", "off", "bf16", "fp16"), default="auto", help="auto: bf16 on CUDA"
    )


def _add_initialisation_flags(p: argparse.ArgumentParser) -> None:
    """The sweep interval, and how the model starts: backbone weights, their learning rate, anchors."""
    p.add_argument("--interval", type=int, default=5, help="keep every n-th LiDAR sweep (5: 2 Hz)")
    p.add_argument("--backbone-checkpoint", default="", help="local path of pretrained backbone weights")
    p.add_argument(
        "--backbone-lr-mult",
        type=float,
        default=None,
        help="learning-rate factor of the image backbone (default: 0.1 with --backbone-checkpoint, else 1.0)",
    )
    p.add_argument(
        "--anchors",
        choices=("kmeans", "default"),
        default="kmeans",
        help="box anchors: k-means of the training box centres, or a fixed spiral over the range",
    )


def _add_checkpoint_flags(p: argparse.ArgumentParser) -> None:
    """Resuming, checkpoints and the rows of metrics.csv."""
    p.add_argument(
        "--resume", default="", help="checkpoint to resume from ('auto': <out>/last.pt if present)"
    )
    p.add_argument(
        "--checkpoint-every", type=int, default=500, help="steps between checkpoints (0: only at the end)"
    )
    p.add_argument("--log-every", type=int, default=10, help="steps between rows of metrics.csv")


def _add_runtime_flags(p: argparse.ArgumentParser) -> None:
    """Seed, augmentation, threads, workers, device and progress bar."""
    p.add_argument("--seed", type=int, default=0, help="seed of the run (plus the process rank)")
    p.add_argument("--deterministic", action="store_true", help="deterministic kernels (slower)")
    p.add_argument(
        "--no-augment",
        action="store_true",
        help="no random image resize/crop and no BEV augmentation (e.g. to check that the model memorises)",
    )
    p.add_argument("--no-grid-mask", action="store_true", help="no image and prior-point grid masking")
    p.add_argument(
        "--segment",
        type=int,
        default=0,
        help="each batch slot walks shuffled pieces of this many samples of a log (0: whole logs)",
    )
    p.add_argument(
        "--min-box-points",
        type=int,
        default=1,
        help="train on the boxes with at least this many LiDAR points inside, the ones av2's evaluator "
        "scores (0: every annotated box)",
    )
    p.add_argument(
        "--repeat-threshold",
        type=float,
        default=0.0,
        help="repeat the pieces that hold rare kinds of object (moving ones apart from standing ones) "
        "within an epoch: a kind in a fraction f of the pieces gives max(1, sqrt(t / f)) copies (0: none)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads per process (on a small CPU more threads than cores per process "
        "oversubscribe it beside the data workers and slow every step)",
    )
    p.add_argument("--num-workers", type=int, default=2, help="data-loader processes")
    p.add_argument(
        "--device", default="", help="cpu or cuda (default: cuda if available; LOCAL_RANK under torchrun)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_export(args: argparse.Namespace) -> int:
    """Export the weights; prints the written file and its size."""
    from pathlib import Path

    from priormap_perception.train.checkpoint import export_weights

    path = export_weights(args.checkpoint, Path(args.out), half=not args.float32)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")  # CLI output
    return 0


# TrainRun fields whose flag is not `--` + the field's name with dashes.
TRAIN_FLAGS = {
    "augment": "--no-augment",
    "grid_mask": "--no-grid-mask",
    "progress": "--no-progress",
    "overrides": "--set",
}


def train_run(args: argparse.Namespace) -> Any:
    """The `TrainRun` of the command line; a refused value names the flag it came from."""
    from pathlib import Path

    from priormap.errors import InvalidArgument
    from priormap_perception.train.run import TrainRun

    try:
        return TrainRun(
            data=Path(args.data),
            out=Path(args.out),
            config=args.config,
            image_hw=None if args.image_hw is None else tuple(args.image_hw),
            overrides=tuple(args.overrides),
            split=args.split,
            logs=None if args.logs is None else tuple(args.logs),
            store=Path(args.store) if args.store else None,
            largest_k=args.largest_k,
            depth_cache=Path(args.depth_cache) if args.depth_cache else None,
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            warmup_steps=args.warmup_steps,
            grad_clip=args.grad_clip,
            amp=args.amp,
            interval=args.interval,
            backbone_checkpoint=args.backbone_checkpoint,
            backbone_lr_mult=args.backbone_lr_mult,
            anchors=args.anchors,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
            seed=args.seed,
            deterministic=args.deterministic,
            segment=args.segment,
            min_box_points=args.min_box_points,
            repeat_threshold=args.repeat_threshold,
            augment=not args.no_augment,
            grid_mask=not args.no_grid_mask,
            threads=args.threads,
            num_workers=args.num_workers,
            device=args.device,
            progress=not args.no_progress,
        )
    except InvalidArgument as exc:
        raise type(exc)(flag_of(exc.field), exc.message) from exc


# Boolean TrainRun fields: the flag that sets them to the value it is given for.
_SWITCHES = {"deterministic": True, "augment": False, "grid_mask": False, "progress": False}


def train_argv(run: Any) -> list[str]:
    """The `priormap train` arguments of a `TrainRun`: `train_run` of their parse is `run` again.

    Every field is written, so the command line's defaults do not matter; None leaves a flag out.
    """
    import dataclasses

    argv: list[str] = []
    for field in dataclasses.fields(run):
        value, flag = getattr(run, field.name), flag_of(field.name)
        if field.name in _SWITCHES:
            if value == _SWITCHES[field.name]:
                argv.append(flag)
        elif field.name == "overrides":
            argv += [item for setting in value for item in ("--set", setting)]
        elif isinstance(value, tuple):
            argv += [flag, *map(str, value)]
        elif value is not None:
            argv += [flag, str(value)]
    return argv


def flag_of(field: str) -> str:
    """The `priormap train` flag of a `TrainRun` field (any other name is returned as it is)."""
    import dataclasses

    from priormap_perception.train.run import TrainRun

    if field not in {f.name for f in dataclasses.fields(TrainRun)}:
        return field
    return TRAIN_FLAGS.get(field, "--" + field.replace("_", "-"))


def run(args: argparse.Namespace) -> int:
    """Train with the settings of the command line."""
    from priormap.errors import PriormapError
    from priormap_perception.train.run import train

    run = train_run(args)
    try:
        train(run)
    except PriormapError as exc:  # name the flag, not the field
        raise type(exc)(flag_of(exc.field), exc.message) from exc
    return 0
