"""The prior-patch picture: drawn where the points are, in the colouring asked for."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from priormap_apps.evaluation.report import plot_prior_patch


def _pixels(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)


def test_prior_patch_draws_the_points_in_the_colouring_asked_for(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(10, 20, 4000), rng.uniform(-5, 5, 4000), rng.uniform(0, 2, 4000)])
    rgb = np.full((len(xyz), 3), 40, dtype=np.uint8)
    sample = ("log", 1)
    empty = plot_prior_patch(xyz[:0], rgb[:0], sample, None, tmp_path / "empty.png")
    height = plot_prior_patch(xyz, rgb, sample, None, tmp_path / "height.png")
    own = plot_prior_patch(xyz, rgb, sample, None, tmp_path / "rgb.png", colour="rgb")
    # the same layout, so the points are where the pictures differ from the empty one
    changed = np.abs(_pixels(height) - _pixels(empty)).sum(-1) > 60
    assert changed.sum() > 500
    rows = np.nonzero(changed)[0]
    assert rows.mean() < _pixels(empty).shape[0] / 2  # 10-20 m ahead: the upper half of the page
    assert not np.array_equal(_pixels(height), _pixels(own))
    with pytest.raises(ValueError, match="colour"):
        plot_prior_patch(xyz, rgb, sample, None, tmp_path / "bad.png", colour="depth")
    assert not (tmp_path / "bad.png").exists()
