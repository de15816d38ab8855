"""The training loop.

AdamW, warm-up + cosine decay, gradient clipping, AMP on GPU, checkpoints with resume, temporal
instance memory across sequential batches, progress and metric logs, optional DDP.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from priormap.data.dataset import Batch
from priormap.errors import InvalidArgument
from priormap_perception.model.denoising import make_denoising
from priormap_perception.model.heads.detection import InstanceMemory
from priormap_perception.model.losses import LossBreakdown, Targets, total_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.train.checkpoint import TrainState, read_checkpoint, save_checkpoint
from priormap_perception.train.gridmask import grid_mask_batch
from priormap_perception.train.metrics import MetricLog

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (defaults: the paper's AV2 schedule scaled by the caller).

    Attributes:
        lr: peak AdamW learning rate.
        backbone_lr_mult: learning-rate factor of the image backbone.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up from `warmup_ratio x lr`.
        warmup_ratio: starting fraction of the warm-up.
        total_steps: length of the cosine schedule (and of training).
        min_lr_ratio: cosine floor as a fraction of `lr`.
        grad_clip: max gradient norm (0: none).
        amp: "auto" (bf16 on CUDA, off on CPU), "off", "bf16" or "fp16" (with a gradient scaler).
        grid_mask: apply image-map grid masking.
        log_every: steps between metric rows.
        checkpoint_every: steps between checkpoints (0: only at the end).
        seed: seed of torch, numpy, Python and the masking stream.
        deterministic: request deterministic kernels (slower).
    """

    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 1e-3
    warmup_steps: int = 500
    warmup_ratio: float = 1.0 / 3.0
    total_steps: int = 1000
    min_lr_ratio: float = 1e-3
    grad_clip: float = 5.0
    amp: Literal["auto", "off", "bf16", "fp16"] = "auto"
    grid_mask: bool = True
    log_every: int = 10
    checkpoint_every: int = 0
    seed: int = 0
    deterministic: bool = False


def seed_everything(seed: int, deterministic: bool) -> None:
    """Seed Python, numpy and torch; optionally require deterministic algorithms."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002  # seeds the legacy global stream third-party code may use
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False


def _stream_seed(seed: int, rank: int, step: int) -> int:
    """One 63-bit seed per (seed, rank, step), for the torch generator of the denoising noise."""
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def _prior_stream(seed: int, rank: int, step: int) -> list[int]:
    """The entropy of the prior-mask stream: apart from the image stream's `[seed, rank(, step)]`."""
    return [seed, rank, step, 1]


def lr_factor(step: int, config: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to `min_lr_ratio` at `total_steps`."""
    if step < config.warmup_steps:
        return config.warmup_ratio + (1 - config.warmup_ratio) * step / max(1, config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / max(1, config.total_steps - config.warmup_steps))
    return config.min_lr_ratio + (1 - config.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def build_optimizer(model: PerceptionModel, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the backbone at `backbone_lr_mult`; no weight decay on norms, biases and anchors."""
    groups: dict[tuple[bool, bool], list[nn.Parameter]] = {}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        backbone = name.startswith("backbone.")
        no_decay = param.ndim <= 1 or name.endswith(".anchors") or name.endswith("instance_feature")
        groups.setdefault((backbone, no_decay), []).append(param)
    params = [
        {
            "params": p,
            "lr": config.lr * (config.backbone_lr_mult if bb else 1.0),
            "weight_decay": 0.0 if nd else config.weight_decay,
        }
        for (bb, nd), p in groups.items()
    ]
    return torch.optim.AdamW(params, lr=config.lr)


def autocast_dtype(config: TrainConfig, device: torch.device) -> torch.dtype | None:
    """The AMP dtype, or None for full precision (CPU always runs fp32 unless asked)."""
    if config.amp == "off" or (config.amp == "auto" and device.type != "cuda"):
        return None
    if config.amp == "fp16":
        return torch.float16
    return torch.bfloat16


class Trainer:
    """Runs optimisation steps over sequential batches, carrying the instance memory between them."""

    def __init__(
        self,
        model: nn.Module,
        config: TrainConfig,
        device: torch.device | str = "cpu",
        out_dir: str | Path | None = None,
        rank: int = 0,
    ) -> None:
        """Set up the optimizer, schedule and logs.

        Args:
            model: a `PerceptionModel`, or a DDP wrapper of one.
            config: optimisation settings.
            device: where the batches go.
            out_dir: checkpoints and metrics (None: neither).
            rank: DDP rank (only rank 0 writes).
        """
        self.model = model
        self.core: PerceptionModel = model.module if hasattr(model, "module") else model  # type: ignore[assignment]  # DDP exposes the wrapped model as .module
        self.config = config
        self.device = torch.device(device)
        self.rank = rank
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.optimizer = build_optimizer(self.core, config)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(s, config))
        self.amp_dtype = autocast_dtype(config, self.device)
        self.scaler = torch.amp.GradScaler(enabled=self.amp_dtype == torch.float16)
        self.state = TrainState(step=0, epoch=0)
        # The image stream keeps the seeding of runs made before the prior had a stream of its own, so
        # camera-only runs replay them exactly.
        self.image_rng = np.random.default_rng([config.seed, rank])
        self.prior_rng = np.random.default_rng(_prior_stream(config.seed, rank, 0))
        self.dn_generator = torch.Generator().manual_seed(_stream_seed(config.seed, rank, 0))
        self.memory: InstanceMemory | None = None
        self._previous: tuple[tuple[str, ...], torch.Tensor] | None = None
        self.metrics = MetricLog(self.out_dir) if (self.out_dir is not None and rank == 0) else None

    def resume(self, path: str | Path) -> TrainState:
        """Restore model, optimizer, schedule, scaler and step from a checkpoint."""
        payload = read_checkpoint(path)
        self.core.load_state_dict(payload["model"])
        if payload["optimizer"] is not None:
            self.optimizer.load_state_dict(payload["optimizer"])
        if payload["scheduler"] is not None:
            self.scheduler.load_state_dict(payload["scheduler"])
        if payload["scaler"] is not None:
            self.scaler.load_state_dict(payload["scaler"])
        if payload["state"] is not None:
            self.state = TrainState(**payload["state"])
        self.image_rng = np.random.default_rng([self.config.seed, self.rank, self.state.step])
        self.prior_rng = np.random.default_rng(_prior_stream(self.config.seed, self.rank, self.state.step))
        self.dn_generator.manual_seed(_stream_seed(self.config.seed, self.rank, self.state.step))
        return self.state

    def checkpoint(self, name: str = "last.pt") -> Path | None:
        """Save to `<out_dir>/<name>` (rank 0 only)."""
        if self.out_dir is None or self.rank != 0:
            return None
        return save_checkpoint(
            self.out_dir / name, self.core, self.optimizer, self.scheduler, self.scaler, self.state
        )

    def _continues(self, batch: Batch) -> torch.Tensor:
        """Rows whose log matches the previous batch's row and whose time moved forward."""
        flags = torch.zeros(len(batch.log_ids), dtype=torch.bool)
        if self._previous is not None and self.memory is not None:
            logs, times = self._previous
            if len(logs) == len(batch.log_ids):
                same = torch.tensor([a == b for a, b in zip(logs, batch.log_ids, strict=True)])
                flags = same & (batch.timestamps_ns > times)
        self._previous = (batch.log_ids, batch.timestamps_ns.clone())
        return flags

    def step(self, batch: Batch) -> LossBreakdown:
        """One optimisation step on a batch (the next frame of each stream)."""
        self.model.train()
        if self.config.grid_mask:
            batch = grid_mask_batch(batch, self.core.config.grid_mask, self.image_rng, self.prior_rng)
        inputs = ModelInputs.from_batch(batch, self.device, self._continues(batch))
        targets = Targets.from_batch(batch, self.core.config, self.device)
        dn = make_denoising(
            targets.boxes,
            targets.box_labels,
            self.core.config.detection,
            self.dn_generator,
            track_ids=targets.box_track_ids,
        )
        with torch.autocast(
            self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None
        ):
            output = self.model(inputs, self.memory, dn=dn)
        losses = total_loss(output, targets, self.core.config)
        self.memory = output.memory
        self.optimizer.zero_grad(set_to_none=True)
        torch.autograd.backward(self.scaler.scale(losses.total))
        if self.config.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.core.parameters(), self.config.grad_clip))
        else:
            grad_norm = float("nan")
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.state = TrainState(self.state.step + 1, self.state.epoch)
        if self.metrics is not None and self.state.step % max(1, self.config.log_every) == 0:
            lr = max(float(v) for v in self.scheduler.get_last_lr())  # the head rate, not the backbone's
            row = {"loss": float(losses.total.detach()), "lr": lr, "grad_norm": grad_norm}
            row.update({k: float(v) for k, v in losses.parts.items()})
            self.metrics.log(self.state.step, row)
        if self.config.checkpoint_every and self.state.step % self.config.checkpoint_every == 0:
            self.checkpoint()
        return losses

    def fit(self, make_epoch: Callable[[int], Iterable[Batch]], progress: bool = True) -> TrainState:
        """Train until `total_steps`.

        `make_epoch(e)` gives the batches of epoch e (e.g. a loader after `sampler.set_epoch(e)`). The
        instance memory is reset between epochs.

        Raises:
            InvalidArgument: an epoch yields no batch.
        """
        from tqdm import tqdm

        bar = tqdm(
            total=self.config.total_steps,
            initial=self.state.step,
            disable=not progress or self.rank != 0,
            desc="train",
            dynamic_ncols=True,
        )
        try:
            while self.state.step < self.config.total_steps:
                seen = 0
                for batch in make_epoch(self.state.epoch):
                    if self.state.step >= self.config.total_steps:
                        break
                    losses = self.step(batch)
                    seen += 1
                    bar.update(1)
                    bar.set_postfix(loss=f"{float(losses.total.detach()):.3f}")
                if seen == 0:
                    raise InvalidArgument(
                        "data", "an epoch yielded no batch (fewer samples than the batch size?)"
                    )
                self.state = TrainState(self.state.step, self.state.epoch + 1)
                self.memory, self._previous = None, None
        finally:
            bar.close()
            self.checkpoint()
            if self.metrics is not None:
                self.metrics.close()
        return self.state
