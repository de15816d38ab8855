"""`priormap eval-ceiling`: the truth moved along camera rays, scored by the real evaluator (AV2 fixture)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from priormap.errors import InvalidArgument
from priormap_apps.cli.main import main
from priormap_apps.evaluation.ceiling import ceiling_detections, range_sigma_m, rig_of
from tests.core.data.av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LOG_ID

from .helpers import FIXTURE_SAMPLES, fixture_reader, write_oracle_predictions


def test_range_error_grows_with_the_square_of_range() -> None:
    sigma = range_sigma_m(np.array([10.0, 20.0, 40.0]), np.full(3, 160.0), np.full(3, 1.6), 1.0)
    assert sigma == pytest.approx([100 / 256, 400 / 256, 1600 / 256])
    assert range_sigma_m(np.array([30.0]), np.array([160.0]), np.array([1.6]), 0.0)[0] == 0.0


def test_boxes_move_along_the_ray_of_the_camera_that_sees_them() -> None:
    reader = fixture_reader()
    rig = rig_of(reader.calibration(LOG_ID), (128, 192))
    truth = ceiling_detections(reader, FIXTURE_SAMPLES[:2], (128, 192), 0.0)
    moved = ceiling_detections(reader, FIXTURE_SAMPLES[:2], (128, 192), 2.0, seed=3)
    assert len(truth) == len(moved) > 0
    xy0, xy1 = truth[["tx_m", "ty_m"]].to_numpy(), moved[["tx_m", "ty_m"]].to_numpy()
    camera, ranges = rig.viewing(xy0)
    centre = rig.centres_xy[camera]
    ray0, ray1 = xy0 - centre, xy1 - centre
    cross = ray0[:, 0] * ray1[:, 1] - ray0[:, 1] * ray1[:, 0]
    assert np.abs(cross) == pytest.approx(0.0, abs=1e-6 * max(1.0, float(np.abs(ray0).max() ** 2)))
    shift = np.linalg.norm(xy1 - xy0, axis=1)
    far, near = ranges > np.median(ranges), ranges <= np.median(ranges)
    assert shift[far].mean() > shift[near].mean()  # a pixel is more metres the farther the box
    assert np.all(np.diff(truth["score"].to_numpy()[np.argsort(ranges)]) <= 0)  # nearer scores higher
    for column in ("tz_m", "length_m", "width_m", "qw", "category"):
        assert (truth[column] == moved[column]).all()
    with pytest.raises(InvalidArgument, match="pixel_error"):
        ceiling_detections(reader, FIXTURE_SAMPLES[:1], (128, 192), -1.0)


def test_cli_scores_the_truth_perfectly_and_less_with_each_pixel_of_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = write_oracle_predictions(tmp_path / "P", FIXTURE_SAMPLES, box_shift_m=(1.0, 0.0, 0.0))
    out = tmp_path / "ceiling"
    argv = ["eval-ceiling", "--predictions", str(run), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main([*argv, "--pixel-error", "0", "1", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| ceiling 1 px |" in printed and "| predictions |" in printed
    results = {r["run"]: r["detection"] for r in json.loads((out / "metrics.json").read_text())["results"]}
    assert results["ceiling 0 px"]["mAP"] == pytest.approx(1.0)
    assert results["ceiling 0 px"]["mAP"] > results["ceiling 1 px"]["mAP"] > results["ceiling 4 px"]["mAP"]
    assert results["predictions"]["mATE"] > 0.5  # the run's own boxes, 1 m off, are scored beside them
