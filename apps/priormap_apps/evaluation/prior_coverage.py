"""How much of a sample's true map its prior patch covers.

Coverage is the share of the true polyline vertices that have a prior point within `radius_m` in the BEV. A
sample its prior does not cover cannot show what the prior does: a held-out drive on streets no earlier
drive saw scores like a camera-only one, whatever the model learnt.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32

COVERAGE_RADIUS_M = 2.0


def map_coverage(
    prior_xy: NDArrayF32, polylines_m: NDArrayF32, radius_m: float = COVERAGE_RADIUS_M
) -> float | None:
    """Share of the vertices of `polylines_m` (P, K, 2) within `radius_m` of a point of `prior_xy` (N, 2).

    None when there is no vertex (nothing to cover).

    Raises:
        InvalidArgument: shapes other than (N, 2) and (P, K, 2), or a radius that is not positive.
    """
    if prior_xy.ndim != 2 or prior_xy.shape[1] != 2:
        raise InvalidArgument("prior_xy", f"expected shape (N, 2), got {prior_xy.shape}")
    if polylines_m.ndim != 3 or polylines_m.shape[2] != 2:
        raise InvalidArgument("polylines_m", f"expected shape (P, K, 2), got {polylines_m.shape}")
    if not radius_m > 0:
        raise InvalidArgument("radius_m", f"must be positive, got {radius_m}")
    vertices = polylines_m.reshape(-1, 2)
    if vertices.shape[0] == 0:
        return None
    if prior_xy.shape[0] == 0:
        return 0.0
    distance, _ = cKDTree(prior_xy).query(vertices, k=1, distance_upper_bound=radius_m)
    return float(np.mean(np.isfinite(distance)))


def coverage_by_log(samples: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """Mean `map_coverage` of each log's samples (`log_id`, `map_coverage` keys; None values left out)."""
    values: dict[str, list[float]] = {}
    for sample in samples:
        value = sample.get("map_coverage")
        if value is not None:
            values.setdefault(str(sample["log_id"]), []).append(float(value))
    return {log: statistics.fmean(v) for log, v in sorted(values.items())}
