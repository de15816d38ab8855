"""One rank of `priormap train` under torchrun, reporting what it did for `test_ddp.py`.

Usage: `python -m torch.distributed.run ... ddp_train_worker.py REPORT_DIR <priormap train arguments>`.
Training runs unchanged; the worker only wraps `Trainer.step`, `Trainer.fit` and the loop's
`save_checkpoint` to write `REPORT_DIR/rank<r>.pt` (the logs it trained on, the process group it saw,
its parameters after training) and `REPORT_DIR/saved-rank<r>-<n>` for each checkpoint it wrote. With
`NO_BOXES_RANK=r` set, rank r trains on its batches with every box masked out.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.distributed as dist

from priormap.data.dataset import Batch
from priormap_apps.cli.main import main
from priormap_perception.model.losses import LossBreakdown
from priormap_perception.train import loop
from priormap_perception.train.checkpoint import TrainState
from priormap_perception.train.checkpoint import save_checkpoint as real_save


def run(report: Path, argv: list[str]) -> int:
    """Train with `argv` and write this rank's report under `report`."""
    rank = int(os.environ["RANK"])
    real_step, real_fit = loop.Trainer.step, loop.Trainer.fit
    logs: list[str] = []
    saves: list[Path] = []

    def step(self: loop.Trainer, batch: Batch) -> LossBreakdown:
        logs.extend(batch.log_ids)
        if str(rank) == os.environ.get("NO_BOXES_RANK"):
            # A rank whose batch has no box makes no denoising queries: the collectives must still match.
            batch = dataclasses.replace(batch, box_mask=torch.zeros_like(batch.box_mask))
        return real_step(self, batch)

    def fit(
        self: loop.Trainer, make_epoch: Callable[[int], Iterable[Batch]], progress: bool = True
    ) -> TrainState:
        state = real_fit(self, make_epoch, progress)
        summary = {
            "rank": rank,
            "world_size": dist.get_world_size() if dist.is_initialized() else 1,
            "ddp": isinstance(self.model, torch.nn.parallel.DistributedDataParallel),
            "step": state.step,
            "logs": logs,
            "params": {n: p.detach().clone() for n, p in self.core.named_parameters()},
        }
        torch.save(summary, report / f"rank{rank}.pt")
        return state

    def save(path: str | Path, *args: Any, **kwargs: Any) -> Path:
        saves.append(Path(path))
        (report / f"saved-rank{rank}-{len(saves)}").write_text(str(path))
        return real_save(path, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(loop.Trainer, "step", step)
        patch.setattr(loop.Trainer, "fit", fit)
        patch.setattr(loop, "save_checkpoint", save)
        return main(argv)


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1]), sys.argv[2:]))
