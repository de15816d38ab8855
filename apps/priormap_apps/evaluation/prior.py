"""How close a prior map is to a reference map of the same drives, as the model receives it.

For each sample, both maps are queried as the model's prior is (the sample's own log and the traversals
near it in time excluded), cropped to the BEV square around the ego, and compared point to point:
- accuracy at t: the share of the map's points with a reference point within t metres (are the points
  on surfaces?);
- completeness at t: the share of the reference's points with a map point within t (are the surfaces
  there?).
These are the accuracy / completeness measures of multi-view-stereo benchmarks. With a reference built
from the synthetic world's true depth over the same drives, they measure the reconstruction alone.

Notation:
    N: points of the evaluated map in one sample's square; M: points of the reference there.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from priormap.data.samples import Sample
from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32, NDArrayF64

PriorPoints = Callable[[Sample], NDArrayF32]
"""A sample's prior points, (N, 3 + F) with xyz in its ego frame (`priormap_perception.prior`)."""

DEFAULT_THRESHOLDS_M = (0.25, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class PriorAccuracy:
    """Accuracy and completeness pooled over the samples (every point weighs the same).

    Attributes:
        samples: samples compared.
        thresholds_m: the distances t.
        points: map points compared (all samples).
        reference_points: reference points compared.
        accuracy: per threshold, the share of map points with a reference point within t.
        completeness: per threshold, the share of reference points with a map point within t.
        median_error_m: median distance from a map point to the nearest reference point.
        empty_samples: samples whose map or reference had no point in the square.
    """

    samples: int
    thresholds_m: tuple[float, ...]
    points: int
    reference_points: int
    accuracy: tuple[float, ...]
    completeness: tuple[float, ...]
    median_error_m: float
    empty_samples: int = 0

    def to_json(self) -> dict[str, Any]:
        """Plain numbers (NaN as None)."""

        def clean(v: float) -> float | None:
            return None if not np.isfinite(v) else float(v)

        return {
            "samples": self.samples,
            "thresholds_m": list(self.thresholds_m),
            "points": self.points,
            "reference_points": self.reference_points,
            "accuracy": [clean(v) for v in self.accuracy],
            "completeness": [clean(v) for v in self.completeness],
            "median_error_m": clean(self.median_error_m),
            "empty_samples": self.empty_samples,
        }


def nearest_distances(points: NDArrayF64, reference: NDArrayF64) -> NDArrayF64:
    """(N,) distance from each of the (N, 3) points to the nearest of the (M, 3) reference points.

    Infinite where the reference is empty.
    """
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.zeros(0)
    if len(reference) == 0:
        return np.full(len(points), np.inf)
    distances, _ = cKDTree(reference).query(points, k=1)
    return np.asarray(distances, np.float64)


@dataclass
class _Pool:
    forward: list[NDArrayF64] = field(default_factory=list)
    backward: list[NDArrayF64] = field(default_factory=list)
    empty: int = 0


def evaluate_prior(
    samples: Iterable[Sample],
    prior: PriorPoints,
    reference: PriorPoints,
    thresholds_m: Sequence[float] = DEFAULT_THRESHOLDS_M,
    half_width_m: float = 51.2,
) -> PriorAccuracy:
    """Compare `prior` with `reference` on every sample, within `half_width_m` (L-infinity) of the ego.

    Raises:
        InvalidArgument: no threshold, a threshold <= 0, or a half width <= 0.
    """
    thresholds = tuple(float(t) for t in thresholds_m)
    if not thresholds or min(thresholds) <= 0:
        raise InvalidArgument("thresholds", f"need positive distances, got {list(thresholds_m)}")
    if half_width_m <= 0:
        raise InvalidArgument("half_width_m", f"must be > 0, got {half_width_m}")
    pool = _Pool()
    count = 0
    for sample in samples:
        count += 1
        ours, theirs = _square(prior(sample), half_width_m), _square(reference(sample), half_width_m)
        pool.empty += int(len(ours) == 0 or len(theirs) == 0)
        pool.forward.append(nearest_distances(ours, theirs))
        pool.backward.append(nearest_distances(theirs, ours))
    forward = np.concatenate(pool.forward) if pool.forward else np.zeros(0)
    backward = np.concatenate(pool.backward) if pool.backward else np.zeros(0)
    return PriorAccuracy(
        samples=count,
        thresholds_m=thresholds,
        points=int(forward.size),
        reference_points=int(backward.size),
        accuracy=tuple(_share(forward, t) for t in thresholds),
        completeness=tuple(_share(backward, t) for t in thresholds),
        median_error_m=float(np.median(forward)) if forward.size else float("nan"),
        empty_samples=pool.empty,
    )


def _square(points: NDArrayF32, half_width_m: float) -> NDArrayF64:
    xyz = np.asarray(points[:, :3], np.float64)
    keep = (np.abs(xyz[:, 0]) <= half_width_m) & (np.abs(xyz[:, 1]) <= half_width_m)
    return xyz[keep]


def _share(distances: NDArrayF64, threshold: float) -> float:
    return float(np.mean(distances <= threshold)) if distances.size else float("nan")


def plot_prior_accuracy(results: Sequence[tuple[str, PriorAccuracy]], path: Any) -> None:
    """Accuracy and completeness against the threshold, one line per evaluated map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for name, result in results:
        for ax, values in zip(axes, (result.accuracy, result.completeness), strict=True):
            ax.plot(result.thresholds_m, values, marker="o", label=name)
    ticks = sorted({t for _, result in results for t in result.thresholds_m})
    for ax, title in zip(axes, ("accuracy (map points near a true surface)", "completeness"), strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("distance threshold, m")
        ax.set_xscale("log")
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
