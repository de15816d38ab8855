"""Sequential (temporal) batch sampling: each batch slot walks logs, or pieces of them, in time order.

Pieces holding rare kinds of object can be repeated within an epoch (repeat-factor sampling, LVIS,
Gupta et al. 2019): a kind held by a fraction f of the pieces gives them max(1, sqrt(t / f)) copies,
a piece the largest factor of its kinds, the fraction rounded at random each epoch.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from priormap.data.samples import Boxes3D
from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument

MOVING_MPS = 0.3
"""A box whose track moves at this speed or more (city frame) counts as a moving one of its class."""


def box_kinds(boxes: Boxes3D | None, *, min_points: int, range_m: float) -> frozenset[str]:
    """The kinds of object a sample holds: each category, as `CATEGORY:moving` where its track moves.

    Only the boxes a training target is drawn for count: at least `min_points` LiDAR points inside and a
    centre within `range_m` of the ego (in the ground plane).
    """
    if boxes is None or len(boxes) == 0:
        return frozenset()
    near = np.hypot(boxes.center_m[:, 0], boxes.center_m[:, 1]) <= range_m
    keep = near & (boxes.num_interior_pts >= min_points)
    speed = np.hypot(boxes.velocity_mps[:, 0], boxes.velocity_mps[:, 1])
    moving = boxes.velocity_valid & (speed >= MOVING_MPS)
    return frozenset(
        f"{boxes.category[i]}:moving" if moving[i] else boxes.category[i] for i in np.flatnonzero(keep)
    )


def repeat_factors(kinds: Sequence[frozenset[str]], threshold: float) -> list[float]:
    """Per unit (a piece of a log): max over its kinds of max(1, sqrt(threshold / fraction of units)).

    Units without any kind, and every unit at `threshold` 0, get 1.
    """
    if not threshold >= 0:  # also NaN
        raise InvalidArgument("repeat_threshold", f"must be >= 0, got {threshold}")
    counts: dict[str, int] = defaultdict(int)
    for unit in kinds:
        for kind in unit:
            counts[kind] += 1
    n = max(1, len(kinds))
    factor = {k: max(1.0, math.sqrt(threshold * n / c)) for k, c in counts.items()}
    return [max((factor[k] for k in unit), default=1.0) for unit in kinds]


class StreamBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Batches of `batch_size` indices; slot j of consecutive batches follows one log in time order.

    Logs are shuffled per epoch (seeded), split across DDP ranks (`logs[rank::world_size]`), and dealt to
    the slots; an epoch ends when the first slot runs out, so every batch is full. With `segment` > 0
    each log is cut into pieces of that many samples, and the pieces are shuffled and dealt instead: a
    slot still walks a few frames in order (the instance bank carries across them), but consecutive
    steps no longer see the same street for a whole log, where with few slots (a small batch) the
    gradients of a log's near-identical frames pull the model one way for tens of steps.

    With `kinds` (per key, `box_kinds`) and `repeat_threshold` > 0, pieces (or whole logs) holding rare
    kinds are dealt more than once an epoch (`repeat_factors`); at 0 the order is the one without.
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
        segment: int = 0,
        kinds: Sequence[frozenset[str]] | None = None,
        repeat_threshold: float = 0.0,
    ) -> None:
        """Index the samples by log, and the repeat factor of every piece.

        Raises:
            InvalidArgument: a negative `segment` or `repeat_threshold`, or `kinds` not one per key.
            InvalidArgument: fewer logs than DDP ranks (a rank without a log has no batch; every rank
                raises this, rather than one rank failing while the others wait in an all-reduce).
        """
        super().__init__()
        if segment < 0:
            raise InvalidArgument("segment", f"must be >= 0 samples (0: whole logs), got {segment}")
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
        self.segment = segment
        self.epoch = 0
        self.repeats: dict[int, float] = {}
        if not repeat_threshold >= 0:  # also NaN
            raise InvalidArgument("repeat_threshold", f"must be >= 0, got {repeat_threshold}")
        if repeat_threshold > 0:
            if kinds is None or len(kinds) != len(keys):
                raise InvalidArgument("kinds", f"need one set of kinds per key ({len(keys)})")
            self.repeats = self._piece_repeats(kinds, repeat_threshold)

    def _cut(self, log: str) -> list[list[int]]:
        """A log's pieces (the whole log without `segment`)."""
        samples = self.logs[log]
        if not self.segment:
            return [samples]
        return [samples[i : i + self.segment] for i in range(0, len(samples), self.segment)]

    def _piece_repeats(self, kinds: Sequence[frozenset[str]], threshold: float) -> dict[int, float]:
        """The first sample index of every piece -> the piece's repeat factor."""
        pieces = [piece for log in self.logs for piece in self._cut(log)]
        units = [frozenset[str]().union(*(kinds[i] for i in piece)) for piece in pieces]
        return {piece[0]: r for piece, r in zip(pieces, repeat_factors(units, threshold), strict=True)}

    def _repeated(self, pieces: list[list[int]], rng: np.random.Generator) -> list[list[int]]:
        """Each piece floor(r) times, once more with probability frac(r)."""
        out = []
        for piece, draw in zip(pieces, rng.random(len(pieces)), strict=True):
            r = self.repeats[piece[0]]
            out.extend([piece] * (int(r) + int(draw < r - int(r))))
        return out

    def set_epoch(self, epoch: int) -> None:
        """Change the log order (call once per epoch)."""
        self.epoch = epoch

    def _streams(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        names = list(self.logs)
        if self.shuffle:
            names = [names[i] for i in rng.permutation(len(names))]
        pieces = [piece for log in names[self.rank :: self.world_size] for piece in self._cut(log)]
        if self.repeats:
            pieces = self._repeated(pieces, rng)
        if (self.segment or self.repeats) and self.shuffle:
            pieces = [pieces[i] for i in rng.permutation(len(pieces))]
        streams: list[list[int]] = [[] for _ in range(self.batch_size)]
        for j, piece in enumerate(pieces):
            shortest = (
                min(range(self.batch_size), key=lambda s: (len(streams[s]), s)) if j >= self.batch_size else j
            )
            streams[shortest].extend(piece)
        return streams

    def __iter__(self) -> Iterator[list[int]]:
        streams = self._streams()
        for step in range(len(self)):
            yield [s[step] for s in streams]

    def __len__(self) -> int:
        return min((len(s) for s in self._streams()), default=0)
