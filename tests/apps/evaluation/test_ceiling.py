"""`priormap eval-ceiling`: the truth moved along camera rays, scored by the real evaluator (AV2 fixture)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from priormap.errors import InvalidArgument
from priormap_apps.cli.main import main
from priormap_apps.evaluation.ceiling import ceiling_detections, range_sigma_m, ranked_by_truth, rig_of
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


def test_reranking_scores_each_box_by_its_distance_to_the_truth_of_its_class() -> None:
    reader = fixture_reader()
    truth = ceiling_detections(reader, FIXTURE_SAMPLES[:1], (128, 192), 0.0)
    first = truth.iloc[[0]]
    near, far = first.copy(), first.copy()
    near["tx_m"] += 0.5
    far["tx_m"] += 3.0
    other = first.copy()
    other["category"] = "NO_SUCH_CLASS"
    boxes = pd.concat([far.assign(score=0.9), near.assign(score=0.1), other.assign(score=0.8)])
    ranked = ranked_by_truth(boxes, truth)
    best = np.linalg.norm(
        truth[truth.category == first.category.iloc[0]][["tx_m", "ty_m"]].to_numpy()
        - near[["tx_m", "ty_m"]].to_numpy(),
        axis=1,
    ).min()
    assert ranked.score.iloc[1] == pytest.approx(1 / (1 + best))
    assert ranked.score.iloc[1] > ranked.score.iloc[0] > 0  # the near box now ranks first
    assert ranked.score.iloc[2] == 0.0  # no truth of its class in the sample
    assert (ranked.tx_m.to_numpy() == boxes.tx_m.to_numpy()).all()


def test_cli_rerank_puts_a_runs_true_boxes_above_its_confident_false_ones(tmp_path: Path) -> None:
    run = write_oracle_predictions(tmp_path / "P", FIXTURE_SAMPLES, box_shift_m=(0.3, 0.0, 0.0))
    predictions = run / "detections.feather"
    boxes = pd.read_feather(predictions)
    decoys = boxes.assign(tx_m=boxes.tx_m + 8.0, score=0.9)  # confident boxes where nothing is
    pd.concat([boxes.assign(score=0.1), decoys], ignore_index=True).to_feather(predictions)
    out = tmp_path / "ceiling"
    argv = ["eval-ceiling", "--predictions", str(run), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main([*argv, "--pixel-error", "0", "--rerank", "--out", str(out)]) == 0
    results = {r["run"]: r["detection"] for r in json.loads((out / "metrics.json").read_text())["results"]}
    assert results["predictions"]["mAP"] < 0.8
    assert results["its boxes, ranked by the truth"]["mAP"] > 0.95  # (a decoy may land near another object)
