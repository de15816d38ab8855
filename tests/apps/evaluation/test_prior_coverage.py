"""Prior coverage: the share of true map vertices with a prior point nearby."""

from __future__ import annotations

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap_apps.evaluation.prior_coverage import coverage_by_log, map_coverage


def test_coverage_counts_the_vertices_with_a_prior_point_within_the_radius() -> None:
    lines = np.array(
        [[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]], [[0.0, 4.0], [5.0, 4.0], [10.0, 4.0]]], np.float32
    )
    prior = np.array([[0.0, 1.9], [5.0, -1.0], [30.0, 30.0]], np.float32)
    # (0, 0) and (5, 0) are within 2 m; (0, 4) is 2.1 m from (0, 1.9): not covered
    assert map_coverage(prior, lines) == pytest.approx(2 / 6)
    assert map_coverage(prior, lines, radius_m=2.2) == pytest.approx(3 / 6)
    assert map_coverage(np.zeros((0, 2), np.float32), lines) == 0.0
    assert map_coverage(prior, np.zeros((0, 20, 2), np.float32)) is None


def test_bad_shapes_and_radii_are_refused() -> None:
    lines = np.zeros((1, 3, 2), np.float32)
    with pytest.raises(InvalidArgument):
        map_coverage(np.zeros((4, 3), np.float32), lines)
    with pytest.raises(InvalidArgument):
        map_coverage(np.zeros((4, 2), np.float32), lines.reshape(3, 2))
    with pytest.raises(InvalidArgument):
        map_coverage(np.zeros((4, 2), np.float32), lines, radius_m=0.0)


def test_coverage_by_log_averages_each_log_and_skips_samples_without_lines() -> None:
    samples = [
        {"log_id": "b", "map_coverage": 0.5},
        {"log_id": "a", "map_coverage": 1.0},
        {"log_id": "b", "map_coverage": 0.0},
        {"log_id": "b", "map_coverage": None},
        {"log_id": "c"},
    ]
    assert coverage_by_log(samples) == {"a": 1.0, "b": 0.25}
