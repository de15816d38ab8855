"""One training run as a typed function: `train(TrainRun(...)) -> checkpoint path`.

`priormap train` and the ablation both call `train`; the run's settings are one frozen dataclass,
checked when it is made, so a bad value is refused before torch, data or a model are touched.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from priormap.errors import InvalidArgument, NotFound

if TYPE_CHECKING:
    from priormap_perception.model.config import ModelConfig
    from priormap_perception.prior import ServicePriorProvider

Amp = Literal["auto", "off", "bf16", "fp16"]
Anchors = Literal["kmeans", "default"]


@dataclass(frozen=True)
class TrainRun:
    """The settings of one training run (the `priormap train` flags of the same names).

    Attributes:
        data: AV2-layout dataset root (holds split directories).
        out: directory of checkpoints and metrics.csv.
        config: model preset, optionally with a variant (`tiny:geometry`).
        image_hw: network input size instead of the preset's.
        overrides: `KEY=VALUE` settings of the preset (`model.config_io.with_overrides`).
        split: split directory to train on.
        logs: train on these logs of the split only (None: all).
        store: local map store of the prior (None: train without a prior).
        largest_k: query only the k largest layers per tile (0: all layers).
        depth_cache: directory caching each sweep's LiDAR depth targets (None: project every read).
        steps: optimizer steps in total (the cosine schedule's length).
        batch_size: samples per step and process.
        lr, warmup_steps, grad_clip, amp: optimisation (`TrainConfig`).
        interval: keep every n-th LiDAR sweep.
        backbone_checkpoint: local pretrained backbone weights ("" for none).
        backbone_lr_mult: backbone learning-rate factor (None: 0.1 with a backbone checkpoint, else 1).
        anchors: k-means of the training box centres, or the fixed default spiral.
        resume: checkpoint to resume from ("auto": `out/last.pt` if present; "" for none).
        checkpoint_every, log_every: steps between checkpoints and metric rows.
        seed: seed of the run (plus the process rank).
        deterministic: deterministic kernels (slower).
        segment: samples per piece of a log that a batch slot walks in order (0: whole logs;
            `StreamBatchSampler`).
        min_box_points: train on the boxes with at least this many LiDAR points inside, the ones the
            evaluator scores (0: every annotated box; `DatasetConfig.min_box_points`).
        repeat_threshold: repeat pieces holding rare kinds of object, moving ones apart from standing
            ones (`train.sampler.repeat_factors`; 0: every piece once an epoch).
        augment: random image resize/crop and BEV augmentation.
        grid_mask: image and prior-point grid masking.
        threads: torch intra-op threads per process.
        num_workers: data-loader processes.
        device: "cpu" or "cuda" ("" for cuda when available; LOCAL_RANK under torchrun).
        progress: show a progress bar.
    """

    data: Path
    out: Path
    config: str = "tiny"
    image_hw: tuple[int, int] | None = None
    overrides: tuple[str, ...] = ()
    split: str = "train"
    logs: tuple[str, ...] | None = None
    store: Path | None = None
    largest_k: int = 0
    depth_cache: Path | None = None
    steps: int = 1000
    batch_size: int = 1
    lr: float = 2e-4
    warmup_steps: int = 500
    grad_clip: float = 5.0
    amp: Amp = "auto"
    interval: int = 5
    backbone_checkpoint: str = ""
    backbone_lr_mult: float | None = None
    anchors: Anchors = "kmeans"
    resume: str = ""
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 0
    deterministic: bool = False
    segment: int = 0
    min_box_points: int = 1
    repeat_threshold: float = 0.0
    augment: bool = True
    grid_mask: bool = True
    threads: int = 1
    num_workers: int = 2
    device: str = ""
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "threads", "interval"):
            if getattr(self, name) <= 0:
                raise InvalidArgument(name, f"must be positive, got {getattr(self, name)}")
        for name in (
            "largest_k",
            "num_workers",
            "warmup_steps",
            "checkpoint_every",
            "lr",
            "grad_clip",
            "segment",
            "min_box_points",
            "repeat_threshold",
        ):
            if getattr(self, name) < 0:
                raise InvalidArgument(name, f"must be >= 0, got {getattr(self, name)}")
        if not math.isfinite(self.repeat_threshold):
            raise InvalidArgument("repeat_threshold", f"must be a finite number, got {self.repeat_threshold}")
        if self.log_every <= 0:
            raise InvalidArgument("log_every", f"must be positive, got {self.log_every}")
        if self.backbone_lr_mult is not None and self.backbone_lr_mult < 0:
            raise InvalidArgument("backbone_lr_mult", f"must be >= 0, got {self.backbone_lr_mult}")
        if self.amp not in ("auto", "off", "bf16", "fp16"):
            raise InvalidArgument("amp", f"must be auto, off, bf16 or fp16, got {self.amp!r}")
        if self.anchors not in ("kmeans", "default"):
            raise InvalidArgument("anchors", f"must be kmeans or default, got {self.anchors!r}")

    @property
    def checkpoint(self) -> Path:
        """The checkpoint the run writes (and `resume="auto"` resumes from)."""
        return self.out / "last.pt"


def train(run: TrainRun) -> Path:
    """Train; returns the checkpoint path. torch's deterministic and thread settings are put back after.

    Raises:
        InvalidArgument: a setting the model or the data refuses (e.g. a store for a preset without a
            map encoder, batches the samples cannot fill).
        NotFound: the split directory or the store does not exist.
    """
    import torch

    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    threads = torch.get_num_threads()
    try:
        _train(run)
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)
        torch.set_num_threads(threads)
    return run.checkpoint


def model_config(run: TrainRun) -> ModelConfig:
    """The run's model configuration: the preset, its input size, overrides and backbone weights."""
    from priormap_perception.model.config_io import load_config, with_overrides

    config = load_config(run.config)
    if run.image_hw is not None:
        height, width = run.image_hw
        config = dataclasses.replace(
            config, name=f"{config.name}@{height}x{width}", image_hw=(height, width)
        )  # ModelConfig checks the size
    config = with_overrides(config, list(run.overrides))
    if run.backbone_checkpoint:
        config = dataclasses.replace(
            config,
            backbone=dataclasses.replace(config.backbone, checkpoint=run.backbone_checkpoint, norm_eval=True),
        )
    return config


def _prior_provider(run: TrainRun, config: ModelConfig) -> ServicePriorProvider | None:
    """The store's prior provider, or None for a run without a store."""
    if run.store is None:
        return None
    if config.map_encoder is None:
        raise InvalidArgument("store", f"preset {config.name} has no map encoder; drop the store")
    if not run.store.is_dir():
        raise NotFound("store", f"no map store at {run.store}")
    from priormap_perception.prior import PriorLayout, open_store_provider

    layout = PriorLayout.of(config.map_encoder)
    return open_store_provider(
        str(run.store), layout.descriptor_dim, largest_k=run.largest_k, traversal_count=layout.traversal_count
    )


def _train(run: TrainRun) -> None:
    """Build data, model and trainer, then train (torch is imported here, not at CLI start-up)."""
    import torch

    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.data.splits import build_index
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.train.ddp import DistributedContext
    from priormap_perception.train.loop import Trainer, seed_everything

    torch.set_num_threads(run.threads)
    config = model_config(run)
    if not (run.data / run.split).is_dir():
        raise NotFound("data", f"no split directory {run.data / run.split}")
    ctx = DistributedContext.from_env(run.device)
    seed_everything(run.seed + ctx.rank, run.deterministic)
    provider = _prior_provider(run, config)
    reader = AV2Reader(run.data, run.split, ReaderConfig(depth_cache_dir=run.depth_cache))
    logs = None if run.logs is None else list(run.logs)
    keys = build_index(reader, logs, interval=run.interval, with_images=True)
    epoch = _loader(run, config, reader, keys, provider, ctx)
    box_anchors = None
    if run.anchors == "kmeans":
        from priormap_perception.train.anchors import training_box_anchors

        box_anchors = training_box_anchors(run.data, run.split, keys, config.detection, run.seed)
    model = ctx.wrap(PerceptionModel(config, box_anchors=box_anchors).to(ctx.device))
    trainer = Trainer(model, _train_config(run), ctx.device, str(run.out), rank=ctx.rank)
    resume = run.resume
    if resume == "auto":
        resume = str(run.checkpoint) if run.checkpoint.is_file() else ""
    if resume:
        trainer.resume(resume)
    try:
        state = trainer.fit(epoch, progress=run.progress)
    finally:
        ctx.close()
    if ctx.rank == 0:
        print(f"trained {state.step} steps; checkpoint {run.checkpoint}")  # CLI output


def _loader(
    run: TrainRun,
    config: ModelConfig,
    reader: Any,
    keys: Sequence[Any],
    provider: ServicePriorProvider | None,
    ctx: Any,
) -> Callable[[int], Any]:
    """`epoch(index) -> loader` of the run's samples, augmentations and prior."""
    import torch

    from priormap.data.augment import BevAugConfig, ImageAugConfig
    from priormap.data.dataset import AV2Dataset, DatasetConfig, collate
    from priormap_perception.prior import prior_box_m
    from priormap_perception.train.sampler import StreamBatchSampler

    h, w = config.image_hw
    dataset = AV2Dataset(
        [reader],
        list(keys),
        DatasetConfig(
            image=ImageAugConfig(w, h, (1.0, 1.1), 0.5) if run.augment else ImageAugConfig(w, h),
            bev=BevAugConfig() if run.augment else None,
            train=True,
            seed=run.seed,
            prior_drive_drop_prob=config.grid_mask.prior_drive_drop_prob if provider is not None else 0.0,
            prior_box_m=prior_box_m(config) if provider is not None else None,
            min_box_points=run.min_box_points,
        ),
        prior_provider=provider,
    )
    sampler = StreamBatchSampler(
        list(keys),
        run.batch_size,
        seed=run.seed,
        rank=ctx.rank,
        world_size=ctx.world_size,
        segment=run.segment,
        kinds=_sample_kinds(run, config, reader, keys) if run.repeat_threshold > 0 else None,
        repeat_threshold=run.repeat_threshold,
    )
    if len(sampler) == 0:
        raise InvalidArgument("batch_size", f"{len(keys)} samples cannot fill batches of {run.batch_size}")
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=run.num_workers,
        persistent_workers=run.num_workers > 0,
    )

    def epoch(index: int) -> Any:
        sampler.set_epoch(index)
        dataset.set_epoch(index)
        return loader

    return epoch


def _sample_kinds(
    run: TrainRun, config: ModelConfig, reader: Any, keys: Sequence[Any]
) -> list[frozenset[str]]:
    """The kinds of object each sample trains on (`train.sampler.box_kinds`)."""
    from priormap_perception.train.sampler import box_kinds

    return [
        box_kinds(
            reader.boxes(k.log_id, k.timestamp_ns),
            min_points=run.min_box_points,
            range_m=config.detection.range_m,
        )
        for k in keys
    ]


def _train_config(run: TrainRun) -> Any:
    """The optimisation settings of the loop."""
    from priormap_perception.train.loop import TrainConfig

    backbone_lr_mult = run.backbone_lr_mult
    if backbone_lr_mult is None:
        # A pretrained backbone is fine-tuned gently; a randomly initialised one must learn at full rate.
        backbone_lr_mult = 0.1 if run.backbone_checkpoint else 1.0
    return TrainConfig(
        lr=run.lr,
        backbone_lr_mult=backbone_lr_mult,
        warmup_steps=run.warmup_steps,
        total_steps=run.steps,
        grad_clip=run.grad_clip,
        amp=run.amp,
        grid_mask=run.grid_mask,
        log_every=run.log_every,
        checkpoint_every=run.checkpoint_every,
        seed=run.seed,
        deterministic=run.deterministic,
    )
