"""Sequential (temporal) batch sampling: each batch slot walks through whole logs in time order."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument


class StreamBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Batches of `batch_size` indices; slot j of consecutive batches follows one log in time order.

    Logs are shuffled per epoch (seeded), split across DDP ranks (`logs[rank::world_size]`), and dealt to
    the slots; an epoch ends when the first slot runs out, so every batch is full.
    """

    def __init__(
        self,
        keys: Sequence[SampleKey],
        batch_size: int,
        *,
        seed: int = 0,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        """Index the samples by log.

        Raises:
            InvalidArgument: fewer logs than DDP ranks (a rank without a log has no batch; every rank
                raises this, rather than one rank failing while the others wait in an all-reduce).
        """
        super().__init__()
        by_log: dict[str, list[tuple[int, int]]] = defaultdict(list)
        for i, key in enumerate(keys):
            by_log[key.log_id].append((key.timestamp_ns, i))
        self.logs = {log: [i for _, i in sorted(v)] for log, v in sorted(by_log.items())}
        if keys and len(self.logs) < world_size:
            raise InvalidArgument(
                "world_size",
                f"{len(self.logs)} logs cannot be split over {world_size} ranks (one log or more each)",
            )
        self.batch_size = batch_size
        self.seed, self.shuffle = seed, shuffle
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the log order (call once per epoch)."""
        self.epoch = epoch

    def _streams(self) -> list[list[int]]:
        names = list(self.logs)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(names))
            names = [names[i] for i in order]
        mine = names[self.rank :: self.world_size]
        streams: list[list[int]] = [[] for _ in range(self.batch_size)]
        for j, log in enumerate(mine):
            shortest = (
                min(range(self.batch_size), key=lambda s: (len(streams[s]), s)) if j >= self.batch_size else j
            )
            streams[shortest].extend(self.logs[log])
        return streams

    def __iter__(self) -> Iterator[list[int]]:
        streams = self._streams()
        for step in range(len(self)):
            yield [s[step] for s in streams]

    def __len__(self) -> int:
        return min((len(s) for s in self._streams()), default=0)
