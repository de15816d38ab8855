"""Torch DDP through `torchrun`: the process group, the device of each rank and the model wrapper.

`torchrun --nproc_per_node=G -m priormap_apps.cli.main train ...` sets RANK, LOCAL_RANK and
WORLD_SIZE; without them training runs in one process. Each rank walks its own share of the logs
(`StreamBatchSampler`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in the job.

    Attributes:
        rank: global rank.
        world_size: number of processes.
        device: this rank's device.
    """

    rank: int
    world_size: int
    device: torch.device

    @classmethod
    def from_env(cls, device: str = "") -> DistributedContext:
        """Initialise the process group when started by torchrun (NCCL on CUDA, Gloo on CPU)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = (device or ("cuda" if torch.cuda.is_available() else "cpu")).startswith("cuda")
        dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
        if use_cuda:
            torch.cuda.set_device(dev)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if use_cuda else "gloo")
        return cls(int(os.environ.get("RANK", "0")), world, dev)

    def wrap(self, model: nn.Module) -> nn.Module:
        """DDP-wrap under several processes.

        Parameters may go unused in a step (temporal attention on the first frame of a stream), hence
        `find_unused_parameters`; BatchNorm statistics sync across ranks.
        """
        if self.world_size == 1:
            return model
        if self.device.type == "cuda":
            # torch's SyncBatchNorm.convert_sync_batchnorm is unannotated and has no typed alternative.
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)  # type: ignore[no-untyped-call]
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)

    def close(self) -> None:
        """Tear down the process group."""
        if dist.is_initialized():
            dist.destroy_process_group()
