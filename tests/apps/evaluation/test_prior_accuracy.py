"""Prior-map accuracy and completeness against a reference, on hand-made point sets."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap_apps.evaluation.prior import evaluate_prior, nearest_distances


def _grid(step: float = 1.0, n: int = 10) -> np.ndarray:
    g = np.arange(n, dtype=np.float32) * step
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size, np.float32)], axis=1)


def _const(points: np.ndarray) -> Any:
    return lambda _sample: points


def test_identical_maps_are_accurate_and_complete() -> None:
    grid = _grid()
    result = evaluate_prior([None, None], _const(grid), _const(grid), (0.1, 1.0))  # type: ignore[list-item]
    assert result.samples == 2 and result.points == result.reference_points == 2 * len(grid)
    assert result.accuracy == (1.0, 1.0) and result.completeness == (1.0, 1.0)
    assert result.median_error_m == 0.0 and result.empty_samples == 0


def test_a_shifted_map_is_accurate_only_beyond_its_shift() -> None:
    grid = _grid(step=2.0)
    shifted = grid + np.array([0.3, 0.0, 0.0], np.float32)
    result = evaluate_prior([None], _const(shifted), _const(grid), (0.25, 0.5))  # type: ignore[list-item]
    assert result.accuracy == (0.0, 1.0) and result.completeness == (0.0, 1.0)
    assert result.median_error_m == pytest.approx(0.3, abs=1e-5)


def test_a_partial_map_is_accurate_but_incomplete_and_noise_is_inaccurate() -> None:
    grid = _grid()
    half = grid[grid[:, 0] < 5]  # 50 of the 100 points
    result = evaluate_prior([None], _const(half), _const(grid), (0.5,))  # type: ignore[list-item]
    assert result.accuracy == (1.0,) and result.completeness == (0.5,)
    noisy = np.concatenate([grid, grid + np.array([0.0, 0.0, 3.0], np.float32)])  # half of it 3 m up
    result = evaluate_prior([None], _const(noisy), _const(grid), (0.5,))  # type: ignore[list-item]
    assert result.accuracy == (0.5,) and result.completeness == (1.0,)


def test_points_outside_the_square_are_not_compared() -> None:
    grid = _grid()
    far = np.array([[80.0, 0.0, 0.0]], np.float32)
    result = evaluate_prior(
        [None],  # type: ignore[list-item]
        _const(np.concatenate([grid, far])),
        _const(grid),
        (0.5,),
        half_width_m=51.2,
    )
    assert result.points == len(grid) and result.accuracy == (1.0,)


def test_an_empty_map_counts_as_an_empty_sample() -> None:
    empty = np.zeros((0, 3), np.float32)
    result = evaluate_prior([None], _const(empty), _const(_grid()), (0.5,))  # type: ignore[list-item]
    assert result.empty_samples == 1 and result.points == 0 and result.completeness == (0.0,)
    assert np.isnan(result.accuracy[0])
    assert np.isinf(nearest_distances(_grid().astype(np.float64), np.zeros((0, 3)))).all()


@pytest.mark.parametrize("kwargs", [{"thresholds_m": ()}, {"thresholds_m": (0.0,)}, {"half_width_m": 0.0}])
def test_bad_settings_are_refused(kwargs: dict[str, Any]) -> None:
    grid = _grid()
    with pytest.raises(InvalidArgument):
        evaluate_prior([None], _const(grid), _const(grid), **kwargs)  # type: ignore[list-item]
