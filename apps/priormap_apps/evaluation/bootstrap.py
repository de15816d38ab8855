"""How much of a map-mAP difference the held-out samples alone could make: a paired block bootstrap.

Two runs scored on the same samples differ by a map-mAP difference Δ. Drawn again from the same
drives, other samples would give another Δ; the bootstrap estimates that spread by resampling the
evaluated samples with replacement and scoring both runs on each resample, the same resample for both
(paired). Consecutive samples of a drive see nearly the same scene, so samples are drawn in blocks of
consecutive samples of one log, not one by one: a resample of single samples would treat 0.2 s-apart
frames as independent and understate the spread. The interval is the percentile interval of the
resampled Δ.

This measures the evaluation set's noise only. A second training of the same model (another seed)
varies in ways no resample of the samples can show; the spread over seeds is measured by
`priormap ablation-seeds`. `pool_trainings` puts the two together for the mean of a difference over
several trainings scored on the same samples: the trainings are redrawn as well as the samples.

Matching (protocol steps 2 to 4 of `mapping`) is per sample, so it is computed once; a resample only
re-ranks the matches of its samples (step 5), a sample drawn twice counting twice.

Notation:
    B: number of resamples.
    M: number of blocks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_apps.evaluation.mapping import (
    MapEvalConfig,
    MapGroundTruth,
    SampleMatches,
    match_samples,
    mean_ap,
    rank_and_score,
)
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_map import MapPredictions


@dataclass(frozen=True)
class BootstrapSettings:
    """How the samples are resampled.

    Attributes:
        resamples: B, the number of resamples.
        block: consecutive samples of one log per block (1: samples one by one).
        level: coverage of the interval, in (0, 1).
        seed: seed of the resampling.
    """

    resamples: int = 2000
    block: int = 5
    level: float = 0.95
    seed: int = 0

    def __post_init__(self) -> None:
        if self.resamples < 1:
            raise InvalidArgument("resamples", f"must be at least 1, got {self.resamples}")
        if self.block < 1:
            raise InvalidArgument("block", f"must be at least 1 sample, got {self.block}")
        if not 0.0 < self.level < 1.0:
            raise InvalidArgument("level", f"must lie in (0, 1), got {self.level}")


@dataclass(frozen=True)
class Spread:
    """A value on all samples and its bootstrap interval.

    Attributes:
        value: on the evaluated samples as they are.
        low: lower end of the interval.
        high: upper end of the interval.
    """

    value: float
    low: float
    high: float

    def to_json(self) -> dict[str, float | None]:
        """A JSON object (NaN as null)."""
        return {k: None if math.isnan(v) else v for k, v in vars(self).items()}


@dataclass(frozen=True)
class MapBootstrap:
    """The paired bootstrap of `b` against `a` (Δ = b - a).

    Attributes:
        settings: how it was resampled.
        num_samples: evaluated samples.
        num_blocks: M, blocks the samples fall into.
        map_a: map mAP of run a.
        map_b: map mAP of run b.
        delta: map mAP of b minus that of a.
        share_above_zero: share of the resamples in which b scores above a.
        ap_delta: class name -> AP of b minus that of a.
        delta_draws: (B,) Δ of each resample, in the order the settings' seed draws them (not written
            to JSON; `pool_trainings` reads them).
    """

    settings: BootstrapSettings
    num_samples: int
    num_blocks: int
    map_a: Spread
    map_b: Spread
    delta: Spread
    share_above_zero: float
    ap_delta: Mapping[str, Spread]
    delta_draws: NDArrayF64 = field(default_factory=lambda: np.empty(0), repr=False, compare=False)

    def to_json(self) -> dict[str, Any]:
        """A JSON object."""
        return {
            "resamples": self.settings.resamples,
            "block": self.settings.block,
            "level": self.settings.level,
            "seed": self.settings.seed,
            "num_samples": self.num_samples,
            "num_blocks": self.num_blocks,
            "map_a": self.map_a.to_json(),
            "map_b": self.map_b.to_json(),
            "delta": self.delta.to_json(),
            "share_above_zero": self.share_above_zero,
            "ap_delta": {name: spread.to_json() for name, spread in self.ap_delta.items()},
        }


def sample_blocks(samples: Sequence[SampleId], block: int) -> list[NDArrayI64]:
    """Indices into `samples` of each block, a block never spanning two logs.

    A block is a run of `block` consecutive samples of one log, in time order; a log's last block may be
    shorter.
    """
    by_log: dict[str, list[tuple[int, int]]] = {}
    for index, (log_id, timestamp_ns) in enumerate(samples):
        by_log.setdefault(log_id, []).append((timestamp_ns, index))
    blocks = []
    for log_id in sorted(by_log):
        ordered = [index for _, index in sorted(by_log[log_id])]
        for start in range(0, len(ordered), block):
            blocks.append(np.asarray(ordered[start : start + block], dtype=np.int64))
    return blocks


def _scores(
    matches: Mapping[str, list[SampleMatches]], chosen: NDArrayI64, thresholds: Sequence[float]
) -> tuple[float, dict[str, float]]:
    """(mAP, AP per class) on the samples `chosen` (repeats count), as `evaluate_map` computes them."""
    ap = {}
    for name, per_sample in matches.items():
        values, _, _, _ = rank_and_score([per_sample[i] for i in chosen], thresholds)
        ap[name] = float(np.mean(values))
    return mean_ap(ap), ap


def _spread(value: float, draws: NDArrayF64, level: float) -> Spread:
    finite = draws[np.isfinite(draws)]
    if len(finite) == 0:
        return Spread(value, math.nan, math.nan)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(finite, [tail, 1.0 - tail])
    return Spread(value, float(low), float(high))


def paired_map_bootstrap(
    a: MapPredictions,
    b: MapPredictions,
    ground_truth: Mapping[SampleId, MapGroundTruth],
    samples: Sequence[SampleId],
    config: MapEvalConfig | None = None,
    settings: BootstrapSettings | None = None,
) -> MapBootstrap:
    """Resample the evaluated samples in blocks and score both runs on each resample.

    Args:
        a: the reference run's map predictions (e.g. camera-only).
        b: the compared run's map predictions.
        ground_truth: resampled ground truth of every evaluated sample.
        samples: the evaluated samples (both runs are scored on these only).
        config: the map protocol.
        settings: resampling.

    Returns:
        Point values on all samples, with their percentile intervals.

    Raises:
        InvalidArgument: no samples, or a sample without ground truth.
    """
    config = config or MapEvalConfig()
    settings = settings or BootstrapSettings()
    evaluated = sorted({(str(log), int(ts)) for log, ts in samples})
    if not evaluated:
        raise InvalidArgument("samples", "no samples to resample")
    missing = [s for s in evaluated if s not in ground_truth]
    if missing:
        raise InvalidArgument("ground_truth", f"no ground truth for sample {missing[0]}")
    thresholds = tuple(config.thresholds_m)
    matches_a = match_samples(a, ground_truth, evaluated, config)
    matches_b = match_samples(b, ground_truth, evaluated, config)
    blocks = sample_blocks(evaluated, settings.block)
    every = np.arange(len(evaluated))
    map_a, ap_a = _scores(matches_a, every, thresholds)
    map_b, ap_b = _scores(matches_b, every, thresholds)

    rng = np.random.default_rng(settings.seed)
    draws_a = np.empty(settings.resamples)
    draws_b = np.empty(settings.resamples)
    draws_ap = {name: np.empty(settings.resamples) for name in config.classes}
    for k in range(settings.resamples):
        chosen = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), size=len(blocks))])
        draws_a[k], class_a = _scores(matches_a, chosen, thresholds)
        draws_b[k], class_b = _scores(matches_b, chosen, thresholds)
        for name in config.classes:
            draws_ap[name][k] = class_b[name] - class_a[name]
    delta = draws_b - draws_a
    finite = delta[np.isfinite(delta)]
    return MapBootstrap(
        settings=settings,
        num_samples=len(evaluated),
        num_blocks=len(blocks),
        map_a=_spread(map_a, draws_a, settings.level),
        map_b=_spread(map_b, draws_b, settings.level),
        delta=_spread(map_b - map_a, delta, settings.level),
        share_above_zero=float(np.mean(finite > 0)) if len(finite) else 0.0,
        ap_delta={
            name: _spread(ap_b[name] - ap_a[name], draws_ap[name], settings.level) for name in config.classes
        },
        delta_draws=delta,
    )


@dataclass(frozen=True)
class PooledBootstrap:
    """The mean of one paired difference over n trainings scored on the same samples, with two intervals.

    Attributes:
        num_trainings: n.
        mean: the mean over the trainings of their Δ on all samples.
        sampling: interval of that mean when only the samples are redrawn (the same block resample for
            every training, so it is the mean's own sampling noise).
        total: interval when the trainings are redrawn too (n of them with replacement, beside each
            block resample): both sources of noise. With few trainings it errs narrow, not wide.
        share_above_zero: share of the two-level resamples with a positive mean.
    """

    num_trainings: int
    mean: float
    sampling: Spread
    total: Spread
    share_above_zero: float

    def to_json(self) -> dict[str, Any]:
        """A JSON object (NaN as null)."""
        return {
            "num_trainings": self.num_trainings,
            "mean": None if math.isnan(self.mean) else self.mean,
            "sampling": self.sampling.to_json(),
            "total": self.total.to_json(),
            "share_above_zero": self.share_above_zero,
        }


def pool_trainings(per_training: Sequence[MapBootstrap]) -> PooledBootstrap:
    """Pool the paired bootstraps of one comparison made in n trainings (e.g. seeds) into their mean.

    Every bootstrap must come from the same samples and settings, so that its k-th resample is the
    same samples in each (`paired_map_bootstrap` draws them from the settings' seed). The two-level
    resample k then draws n trainings with replacement and averages their Δ on resample k.

    Raises:
        InvalidArgument: nothing to pool, or bootstraps of other settings, samples or without draws.
    """
    if not per_training:
        raise InvalidArgument("per_training", "no bootstrap to pool")
    first = per_training[0]
    for b in per_training:
        if (b.settings, b.num_samples, b.num_blocks) != (first.settings, first.num_samples, first.num_blocks):
            raise InvalidArgument("per_training", "the bootstraps differ in their settings or samples")
        if len(b.delta_draws) != first.settings.resamples:
            raise InvalidArgument("per_training", "a bootstrap has no resampled differences to pool")
    n, level = len(per_training), first.settings.level
    draws = np.stack([b.delta_draws for b in per_training])  # (n, B)
    mean = float(np.mean([b.delta.value for b in per_training]))
    sampling = draws.mean(axis=0)  # (B,)
    rng = np.random.default_rng([first.settings.seed, 1])  # apart from the block draws' stream
    picks = rng.integers(0, n, size=(first.settings.resamples, n))  # (B, n)
    total = draws[picks, np.arange(first.settings.resamples)[:, None]].mean(axis=1)  # (B,)
    finite = total[np.isfinite(total)]
    return PooledBootstrap(
        num_trainings=n,
        mean=mean,
        sampling=_spread(mean, sampling, level),
        total=_spread(mean, total, level),
        share_above_zero=float(np.mean(finite > 0)) if len(finite) else 0.0,
    )
