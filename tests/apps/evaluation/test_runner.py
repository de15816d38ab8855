"""Runs evaluated together are compared on the samples they share."""

from __future__ import annotations

from pathlib import Path

from priormap_apps.evaluation.predictions import read_predictions
from priormap_apps.evaluation.runner import common_samples

from .helpers import FIXTURE_SAMPLES, write_oracle_predictions


def test_runs_are_compared_on_their_common_samples(tmp_path: Path) -> None:
    a = read_predictions(write_oracle_predictions(tmp_path / "a", FIXTURE_SAMPLES[:3]))
    b = read_predictions(write_oracle_predictions(tmp_path / "b", FIXTURE_SAMPLES[1:4]))
    common, notes = common_samples([("a", a), ("b", b)])
    assert common == tuple(FIXTURE_SAMPLES[1:3])
    assert len(notes) == 2 and "1 of its 3 samples" in notes[0]
