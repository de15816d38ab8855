"""`priormap train`: train the perception model on AV2-layout drives, with prior maps from other logs."""

from __future__ import annotations

import argparse
from typing import Any


def add_settings_argument(p: argparse.ArgumentParser) -> None:
    """`--set KEY=VALUE` (repeatable) into `args.overrides`, for `model.config.with_overrides`."""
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
    p.add_argument(
        "--config",
        default="tiny",
        help="preset: paper, paper-16, tiny, tiny-fine, optionally :no-prior/:geometry/:full",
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
    p.add_argument("--data", required=True, help="AV2-layout dataset root (holds split directories)")
    p.add_argument("--split", default="train", help="split directory to train on")
    p.add_argument(
        "--logs", nargs="+", default=None, help="train on these logs of the split only (default: all)"
    )
    p.add_argument("--prior", default="", help="local map store directory (omit: train without a prior)")
    p.add_argument(
        "--prior-largest-k",
        type=int,
        default=0,
        help="query only the k largest layers per tile (0: all layers)",
    )
    p.add_argument("--out", default="runs/train", help="directory for checkpoints and metrics.csv")
    p.add_argument(
        "--steps", type=int, default=1000, help="optimizer steps in total (cosine schedule length)"
    )
    p.add_argument("--batch-size", type=int, default=1, help="samples per step and process")
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument("--grad-clip", type=float, default=5.0)
    p.add_argument(
        "--amp", choices=("auto", "off", "bf16", "fp16"), default="auto", help="auto: bf16 on CUDA"
    )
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
    p.add_argument(
        "--resume", default="", help="checkpoint to resume from ('auto': <out>/last.pt if present)"
    )
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--deterministic", action="store_true", help="deterministic kernels (slower)")
    p.add_argument(
        "--no-augment",
        action="store_true",
        help="no random image resize/crop and no BEV augmentation (e.g. to check that the model memorises)",
    )
    p.add_argument("--no-grid-mask", action="store_true", help="no image and prior-point grid masking")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads per process (on a small CPU more threads than cores per process "
        "oversubscribe it beside the data workers and slow every step)",
    )
    p.add_argument("--num-workers", type=int, default=2)
    p.add_argument(
        "--device", default="", help="cpu or cuda (default: cuda if available; LOCAL_RANK under torchrun)"
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)

    e = subparsers.add_parser(
        "export-weights", help="write an inference-only copy of a checkpoint (no optimizer; float16 weights)"
    )
    e.add_argument("--checkpoint", required=True, help="a `priormap train` checkpoint (last.pt)")
    e.add_argument("--out", required=True, help="file to write")
    e.add_argument("--float32", action="store_true", help="keep float32 weights (default: float16)")
    e.set_defaults(run=run_export)


def run_export(args: argparse.Namespace) -> int:
    """Export the weights; prints the written file and its size."""
    from pathlib import Path

    from priormap_perception.train.checkpoint import export_weights

    path = export_weights(args.checkpoint, Path(args.out), half=not args.float32)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")  # CLI output
    return 0


def run(args: argparse.Namespace) -> int:
    """Train; torch's deterministic and thread settings are put back afterwards (callers run in process)."""
    import torch

    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    threads = torch.get_num_threads()
    try:
        return _train(args)
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)
        torch.set_num_threads(threads)


def _train(args: argparse.Namespace) -> int:
    """Build data, model and trainer, then train (torch is imported here, not at CLI start-up)."""
    import dataclasses
    from pathlib import Path

    import torch

    from priormap.data.augment import BevAugConfig, ImageAugConfig
    from priormap.data.av2_reader import AV2Reader
    from priormap.data.dataset import AV2Dataset, DatasetConfig, collate
    from priormap.data.splits import build_index
    from priormap.errors import InvalidArgument, NotFound
    from priormap_perception.model.config import preset, with_overrides
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.prior import prior_box_m
    from priormap_perception.train.ddp import DistributedContext
    from priormap_perception.train.loop import TrainConfig, Trainer, seed_everything
    from priormap_perception.train.sampler import StreamBatchSampler

    if args.steps <= 0 or args.batch_size <= 0:
        raise InvalidArgument("steps", "--steps and --batch-size must be positive")
    if args.backbone_lr_mult is not None and args.backbone_lr_mult < 0:
        raise InvalidArgument("backbone-lr-mult", "--backbone-lr-mult must be >= 0")
    if args.prior_largest_k < 0:
        raise InvalidArgument("prior-largest-k", "--prior-largest-k must be >= 0")
    if args.threads <= 0:
        raise InvalidArgument("threads", "--threads must be positive")
    torch.set_num_threads(args.threads)
    config = preset(args.config)
    if args.image_hw is not None:
        height, width = args.image_hw
        config = dataclasses.replace(
            config, name=f"{config.name}@{height}x{width}", image_hw=(height, width)
        )  # ModelConfig checks the size
    config = with_overrides(config, args.overrides)
    if args.backbone_checkpoint:
        config = dataclasses.replace(
            config,
            backbone=dataclasses.replace(
                config.backbone, checkpoint=args.backbone_checkpoint, norm_eval=True
            ),
        )
    if not Path(args.data, args.split).is_dir():
        raise NotFound("data", f"no split directory {Path(args.data, args.split)}")
    ctx = DistributedContext.from_env(args.device)
    seed_everything(args.seed + ctx.rank, args.deterministic)

    provider = None
    if args.prior:
        if config.map_encoder is None:
            raise InvalidArgument("prior", f"preset {config.name} has no map encoder; drop --prior")
        if not Path(args.prior).is_dir():
            raise NotFound("prior", f"no map store at {args.prior}")
        from priormap_perception.prior import open_store_provider

        dim = config.map_encoder.descriptor_dim if config.map_encoder.use_descriptor else 0
        provider = open_store_provider(args.prior, dim, largest_k=args.prior_largest_k)
    reader = AV2Reader(Path(args.data), args.split)
    keys = build_index(reader, args.logs, interval=args.interval, with_images=True)
    h, w = config.image_hw
    dataset = AV2Dataset(
        [reader],
        keys,
        DatasetConfig(
            image=ImageAugConfig(w, h) if args.no_augment else ImageAugConfig(w, h, (1.0, 1.1), 0.5),
            bev=None if args.no_augment else BevAugConfig(),
            train=True,
            seed=args.seed,
            prior_drive_drop_prob=config.grid_mask.prior_drive_drop_prob if provider is not None else 0.0,
            prior_box_m=prior_box_m(config) if provider is not None else None,
        ),
        prior_provider=provider,
    )
    sampler = StreamBatchSampler(
        keys, args.batch_size, seed=args.seed, rank=ctx.rank, world_size=ctx.world_size
    )
    if len(sampler) == 0:
        raise InvalidArgument("batch-size", f"{len(keys)} samples cannot fill batches of {args.batch_size}")
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=args.num_workers,
        persistent_workers=args.num_workers > 0,
    )

    box_anchors = None
    if args.anchors == "kmeans":
        from priormap_perception.train.anchors import training_box_anchors

        box_anchors = training_box_anchors(Path(args.data), args.split, keys, config.detection, args.seed)
    model = ctx.wrap(PerceptionModel(config, box_anchors=box_anchors).to(ctx.device))
    backbone_lr_mult = args.backbone_lr_mult
    if backbone_lr_mult is None:
        # A pretrained backbone is fine-tuned gently; a randomly initialised one must learn at full rate.
        backbone_lr_mult = 0.1 if args.backbone_checkpoint else 1.0
    train_config = TrainConfig(
        lr=args.lr,
        backbone_lr_mult=backbone_lr_mult,
        warmup_steps=args.warmup_steps,
        total_steps=args.steps,
        grad_clip=args.grad_clip,
        amp=args.amp,
        grid_mask=not args.no_grid_mask,
        log_every=args.log_every,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        deterministic=args.deterministic,
    )
    trainer = Trainer(model, train_config, ctx.device, args.out, rank=ctx.rank)
    resume = args.resume
    if resume == "auto":
        resume = str(Path(args.out) / "last.pt") if (Path(args.out) / "last.pt").is_file() else ""
    if resume:
        trainer.resume(resume)

    def epoch(index: int) -> Any:
        sampler.set_epoch(index)
        dataset.set_epoch(index)
        return loader

    try:
        state = trainer.fit(epoch, progress=not args.no_progress)
    finally:
        ctx.close()
    if ctx.rank == 0:
        print(f"trained {state.step} steps; checkpoint {Path(args.out) / 'last.pt'}")  # CLI output
    return 0
