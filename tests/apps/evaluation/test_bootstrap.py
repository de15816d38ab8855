"""The paired block bootstrap of a map-mAP difference: blocks, point values, intervals, errors."""

from __future__ import annotations

import numpy as np
import pytest

from priormap.data.samples import MAP_CLASSES
from priormap.errors import InvalidArgument
from priormap_apps.evaluation.bootstrap import (
    BootstrapSettings,
    paired_map_bootstrap,
    pool_trainings,
    sample_blocks,
)
from priormap_apps.evaluation.mapping import MapGroundTruth, evaluate_map
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_map import MapPredictions

from .helpers import map_predictions

DIVIDER = MAP_CLASSES.index("divider")
BOUNDARY = MAP_CLASSES.index("boundary")
SAMPLES: list[SampleId] = [("log-a", 10 * k) for k in range(12)] + [("log-b", 10 * k) for k in range(8)]


def _line(y: float) -> np.ndarray:
    return np.array([[-10.0, y], [10.0, y]])


def _truth() -> dict[SampleId, MapGroundTruth]:
    """Two dividers and one boundary in every sample."""
    lines, labels = [_line(-3.0), _line(3.0), _line(8.0)], [DIVIDER, DIVIDER, BOUNDARY]
    return {s: MapGroundTruth.from_polylines(lines, labels) for s in SAMPLES}


def _run(shift_m: dict[SampleId, float]) -> MapPredictions:
    """The ground truth of each sample, moved sideways by its shift; the moved elements score lower."""
    rows = []
    for sample in SAMPLES:
        shift = shift_m.get(sample, 0.0)
        for y, label in ((-3.0, DIVIDER), (3.0, DIVIDER), (8.0, BOUNDARY)):
            rows.append((sample, label, 0.5 if shift else 0.9, _line(y + shift)))
    return map_predictions(rows)


def test_blocks_follow_time_within_one_log() -> None:
    shuffled = [SAMPLES[i] for i in np.random.default_rng(0).permutation(len(SAMPLES))]
    blocks = sample_blocks(shuffled, 5)
    members = [[shuffled[i] for i in block] for block in blocks]
    assert [len(m) for m in members] == [5, 5, 2, 5, 3]
    for block in members:
        assert len({log for log, _ in block}) == 1
        times = [ts for _, ts in block]
        assert times == sorted(times) and times[-1] - times[0] == 10 * (len(times) - 1)
    assert sorted(s for m in members for s in m) == sorted(SAMPLES)
    assert [len(b) for b in sample_blocks(SAMPLES, 1)] == [1] * len(SAMPLES)


def test_a_run_against_itself_has_no_spread_of_its_difference() -> None:
    truth = _truth()
    # 1.2 m off in half the samples: those count only at the 1.5 m threshold
    run = _run({s: 1.2 for s in SAMPLES[::2]})
    result = paired_map_bootstrap(run, run, truth, SAMPLES, settings=BootstrapSettings(resamples=300))
    assert result.delta.value == result.delta.low == result.delta.high == 0.0
    assert result.share_above_zero == 0.0
    assert result.map_a == result.map_b
    assert result.map_a.low < result.map_a.value < result.map_a.high  # the samples differ, the mAP spreads


def test_point_values_are_those_of_the_evaluator() -> None:
    truth = _truth()
    a = _run({s: 1.2 for s in SAMPLES[::3]})
    b = _run({s: 0.7 for s in SAMPLES[1::2]})
    result = paired_map_bootstrap(a, b, truth, SAMPLES, settings=BootstrapSettings(resamples=20))
    metrics_a, metrics_b = evaluate_map(a, truth, samples=SAMPLES), evaluate_map(b, truth, samples=SAMPLES)
    assert result.map_a.value == metrics_a.map and result.map_b.value == metrics_b.map
    assert result.delta.value == pytest.approx(metrics_b.map - metrics_a.map, abs=1e-15)
    for name in ("divider", "boundary"):
        assert result.ap_delta[name].value == pytest.approx(
            metrics_b.ap[name] - metrics_a.ap[name], abs=1e-15
        )
    assert result.num_samples == len(SAMPLES) and result.num_blocks == 5


def test_a_run_better_everywhere_has_an_interval_above_zero() -> None:
    truth = _truth()
    worse = _run({s: 1.2 for s in SAMPLES})
    exact = _run({})
    result = paired_map_bootstrap(worse, exact, truth, SAMPLES, settings=BootstrapSettings(resamples=200))
    # the ped-crossing class has no ground truth: AP 0, counted in the mean of the three classes
    assert result.map_b.value == pytest.approx(2.0 / 3.0)
    assert result.map_a.value == pytest.approx(2.0 / 9.0)  # hits at 1.5 m only
    assert 0.0 < result.delta.low <= result.delta.value <= result.delta.high
    assert result.share_above_zero == 1.0
    assert result.ap_delta["ped_crossing"].value == 0.0  # no ground truth, no predictions


def test_a_difference_made_by_one_drive_straddles_zero() -> None:
    truth = _truth()
    # b is exact on log-a and off on log-b, a the other way round: each wins one drive
    a = _run({s: 1.2 for s in SAMPLES if s[0] == "log-a"})
    b = _run({s: 1.2 for s in SAMPLES if s[0] == "log-b"})
    settings = BootstrapSettings(resamples=500, block=4)
    result = paired_map_bootstrap(a, b, truth, SAMPLES, settings=settings)
    # at 0.5 and 1.0 m a run's AP is its share of exact samples: Δ = 2/3 (12 - 8) / 20 = 2/15 for a
    # class with ground truth, and 2/3 of that over the three classes (ped crossings: AP 0 in both)
    assert result.delta.value == pytest.approx(4 / 45)
    assert result.delta.low < 0 < result.delta.high
    # b is ahead when the 5 drawn blocks hold more of log-a's 3 than of log-b's 2: P = 0.68
    assert 0.6 < result.share_above_zero < 0.76
    # blocks of consecutive samples: fewer independent draws, a wider interval than single samples
    single = paired_map_bootstrap(a, b, truth, SAMPLES, settings=BootstrapSettings(resamples=500, block=1))
    assert single.delta.high - single.delta.low < result.delta.high - result.delta.low
    again = paired_map_bootstrap(a, b, truth, SAMPLES, settings=settings)
    assert again == result  # the seed fixes the resamples
    shares = set()
    for seed in range(1, 5):
        other = BootstrapSettings(resamples=500, block=4, seed=seed)
        shares.add(paired_map_bootstrap(a, b, truth, SAMPLES, settings=other).share_above_zero)
    assert len(shares) > 1


def test_pooling_identical_trainings_keeps_their_interval() -> None:
    truth = _truth()
    a = _run({s: 1.2 for s in SAMPLES[::3]})
    b = _run({s: 0.7 for s in SAMPLES[1::2]})
    one = paired_map_bootstrap(a, b, truth, SAMPLES, settings=BootstrapSettings(resamples=300))
    pooled = pool_trainings([one, one, one])
    assert pooled.num_trainings == 3 and pooled.mean == pytest.approx(one.delta.value)
    for spread in (pooled.sampling, pooled.total):
        assert (spread.low, spread.high) == pytest.approx((one.delta.low, one.delta.high))


def test_pooling_redraws_the_trainings_as_well_as_the_samples() -> None:
    """One training gains everywhere, the other not at all: the samples alone cannot reach zero, they can."""
    truth = _truth()
    worse, exact = _run({s: 1.2 for s in SAMPLES}), _run({})
    settings = BootstrapSettings(resamples=400)
    gains = paired_map_bootstrap(worse, exact, truth, SAMPLES, settings=settings)
    same = paired_map_bootstrap(worse, worse, truth, SAMPLES, settings=settings)
    pooled = pool_trainings([gains, same])
    assert pooled.mean == pytest.approx(gains.delta.value / 2)
    assert pooled.sampling.low > 0  # every resample averages a gain with nothing
    assert pooled.total.low == 0.0 < pooled.sampling.low  # a quarter of the draws pick `same` twice
    assert 0.68 < pooled.share_above_zero < 0.82
    with pytest.raises(InvalidArgument, match="no bootstrap"):
        pool_trainings([])
    other = paired_map_bootstrap(worse, exact, truth, SAMPLES, settings=BootstrapSettings(resamples=50))
    with pytest.raises(InvalidArgument, match="settings or samples"):
        pool_trainings([gains, other])
    fewer = paired_map_bootstrap(worse, exact, truth, SAMPLES[:12], settings=settings)
    with pytest.raises(InvalidArgument, match="settings or samples"):
        pool_trainings([gains, fewer])


def test_bad_settings_and_samples_are_refused() -> None:
    for bad in ({"resamples": 0}, {"block": 0}, {"level": 1.0}, {"level": 0.0}):
        with pytest.raises(InvalidArgument):
            BootstrapSettings(**bad)  # type: ignore[arg-type]
    truth = _truth()
    run = _run({})
    with pytest.raises(InvalidArgument, match="no samples"):
        paired_map_bootstrap(run, run, truth, [])
    with pytest.raises(InvalidArgument, match="no ground truth"):
        paired_map_bootstrap(run, run, truth, [*SAMPLES, ("log-c", 0)])
