"""AV2 detection metrics through the official evaluator: hand-computed cases and the real fixture."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from priormap.errors import InvalidArgument
from priormap_apps.evaluation.detection import (
    COMPETITION_CATEGORIES,
    DetectionEvalConfig,
    boxes_to_gt_frame,
    evaluate_detections,
    maps_loaded_once,
)
from priormap_apps.evaluation.matches import score_separation
from priormap_apps.evaluation.predictions_detections import boxes_frame
from tests.core.data.av2_fixture import FIXTURE_LOG, FIXTURE_ROOT, FIXTURE_SPLIT, LOG_ID

from .helpers import FIXTURE_SAMPLES, boxes, fixture_reader

NO_ROI = DetectionEvalConfig(roi=False)
CENTERS = [[10.0, 0.0, 0.0], [20.0, 8.0, 0.0], [-15.0, -6.0, 0.0]]


def test_identity_scores_one_and_official_average_dilutes_by_26() -> None:
    gt = boxes(CENTERS, gt=True)
    m = evaluate_detections(boxes(CENTERS), gt, NO_ROI)
    assert m.averaged_categories == ("REGULAR_VEHICLE",)
    assert (m.cds, m.map, m.mate, m.mase, m.maoe) == (1.0, 1.0, 0.0, 0.0, 0.0)
    # av2's own mean counts the 25 classes without ground truth as CDS 0: round(1/26, 3)
    assert m.official_average["CDS"] == pytest.approx(0.038)
    assert len(m.per_class) == len(COMPETITION_CATEGORIES) == 26
    assert m.per_class["BUS"].num_gt == 0 and m.per_class["BUS"].cds == 0.0


def test_translation_by_one_metre() -> None:
    # Centres at exact binary values, so the distance is exactly 1.0: a TP at 2 and 4 m only (av2: d < t).
    gt = boxes(CENTERS, gt=True)
    m = evaluate_detections(boxes([[x + 1.0, y, z] for x, y, z in CENTERS]), gt, NO_ROI)
    c = m.per_class["REGULAR_VEHICLE"]
    assert c.ap_per_threshold == (0.0, 0.0, 1.0, 1.0)
    assert c.ap == 0.5 and c.ate == pytest.approx(1.0)
    assert m.cds == pytest.approx(0.5 * (0.5 + 1.0 + 1.0) / 3)  # AP x mean(1 - 1/2, 1 - 0, 1 - 0) = 5/12


def test_yaw_and_scale_errors() -> None:
    gt = boxes(CENTERS, gt=True)
    turned = evaluate_detections(boxes(CENTERS, yaw=math.pi / 2), gt, NO_ROI)
    assert turned.maoe == pytest.approx(math.pi / 2)
    assert turned.cds == pytest.approx((1 + 1 + 0.5) / 3)
    doubled = evaluate_detections(boxes(CENTERS, size=(8.0, 4.0, 3.0)), gt, NO_ROI)
    assert doubled.mase == pytest.approx(1 - 1 / 8)  # aligned IoU of a box and its double = 1/8
    assert doubled.cds == pytest.approx((1 + 1 / 8 + 1) / 3)


def test_hand_computed_ap_with_a_false_positive_between_true_positives() -> None:
    # 2 GT; by score: TP (GT0), FP (a duplicate of GT0, whose GT is taken), TP (GT1).
    # precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1; envelope 1, 2/3, 2/3. On the 101 recall samples
    # r = 0, 0.01, ..., 1: 1 for r < 0.5 (50 samples), 2/3 at r = 0.5 (np.interp takes the last of
    # repeated recalls) and 2/3 above (50 samples): AP = (50 + 51 * 2/3) / 101 = 84/101.
    gt = boxes(CENTERS[:2], gt=True)
    dts = boxes([CENTERS[0], [10.3, 0.0, 0.0], CENTERS[1]], scores=[0.9, 0.8, 0.7])
    m = evaluate_detections(dts, gt, NO_ROI)
    c = m.per_class["REGULAR_VEHICLE"]
    assert c.ap_per_threshold == pytest.approx((84 / 101,) * 4)
    assert m.cds == pytest.approx(84 / 101)
    curve = m.pr_curves["REGULAR_VEHICLE"]
    assert curve.precision.tolist() == pytest.approx([1.0, 0.5, 2 / 3])
    assert curve.recall.tolist() == pytest.approx([0.5, 0.5, 1.0])


def test_pooled_matches_count_hits_and_rank_them_against_misses() -> None:
    gt = boxes(CENTERS[:2], gt=True)
    dts = boxes([CENTERS[0], [10.3, 0.0, 0.0], CENTERS[1]], scores=[0.9, 0.8, 0.7])  # TP, duplicate, TP
    pooled = evaluate_detections(dts, gt, NO_ROI).pooled
    assert pooled is not None and (pooled.num_gt, pooled.num_dt) == (2, 3)
    assert pooled.true_positives == (2,) * 4 and pooled.recall == (1.0,) * 4
    assert pooled.precision == pytest.approx((2 / 3,) * 4)
    assert pooled.median_score_tp == pytest.approx((0.8,) * 4) and pooled.median_score_fp == pytest.approx(
        (0.8,) * 4
    )
    assert pooled.separation == (0.5,) * 4  # one TP above the duplicate, one below
    # shifted by exactly 1 m: no hit at 0.5 or 1 m (av2: d < t), every box a hit from 2 m
    shifted = evaluate_detections(
        boxes([[x + 1.0, y, z] for x, y, z in CENTERS]), boxes(CENTERS, gt=True), NO_ROI
    )
    assert shifted.pooled is not None and shifted.pooled.true_positives == (0, 0, 3, 3)
    assert math.isnan(shifted.pooled.median_score_tp[0]) and math.isnan(shifted.pooled.separation[0])
    assert math.isnan(shifted.pooled.median_score_fp[3])


def test_near_bounds_split_misses_into_duplicates_and_wrong_classes() -> None:
    # GT: cars A (10, 0) and B (11.5, 0), car C (20, 8), pedestrian P (-15, -6). Detections: one car box
    # between A and B (0.5 m from A, 1 m from B: the assignment gives it to A), a pedestrian box on C, a
    # car box 3 m from P. Centres are exact binary values, so the distances are exact (av2: hit at d < t).
    gt = boxes([[10.0, 0.0, 0.0], [11.5, 0.0, 0.0], [20.0, 8.0, 0.0], [-15.0, -6.0, 0.0]], gt=True)
    gt.loc[3, "category"] = "PEDESTRIAN"
    dts = boxes(
        [[10.5, 0.0, 0.0], [20.0, 8.0, 0.0], [-12.0, -6.0, 0.0]],
        category=["REGULAR_VEHICLE", "PEDESTRIAN", "REGULAR_VEHICLE"],
        scores=[0.9, 0.7, 0.6],
    )
    pooled = evaluate_detections(dts, gt, NO_ROI).pooled
    assert pooled is not None and pooled.thresholds_m == (0.5, 1.0, 2.0, 4.0)
    assert pooled.recall == pytest.approx((0.0, 0.25, 0.25, 0.25))  # only A is ever a hit
    # B has a box of its class within 2 m, but it is A's; the near bound counts it.
    assert pooled.near_same_class == pytest.approx((0.0, 0.25, 0.5, 0.5))
    # C has a box of the wrong class on it; P one within 4 m.
    assert pooled.near_any_class == pytest.approx((0.25, 0.5, 0.75, 1.0))
    assert pooled.to_json()["near_any_class"] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    # Another sweep's detections never count.
    elsewhere = dts.assign(timestamp_ns=dts["timestamp_ns"] + 1)
    moved = evaluate_detections(elsewhere, gt, NO_ROI).pooled
    assert moved is not None and moved.near_any_class == (0.0,) * 4


def test_score_separation_is_the_rank_probability() -> None:
    hi, lo = np.array([0.9, 0.8]), np.array([0.1, 0.2, 0.3])
    assert score_separation(hi, lo) == 1.0 and score_separation(lo, hi) == 0.0
    assert score_separation(np.array([0.5]), np.array([0.5, 0.4])) == 0.75  # a tie counts half
    assert math.isnan(score_separation(np.array([]), lo))


def test_a_higher_ranked_far_false_positive_blocks_its_nearest_ground_truth() -> None:
    # av2's greedy assignment: each detection goes to its nearest GT and only the first per GT counts,
    # so the far FP (nearest GT: GT1) ranked first turns the later exact hit on GT1 into an FP too.
    # TP flags F, T, F: recall 0, 1/2, 1/2, precision 0, 1/2, 1/3, envelope 1/2, 1/2, 1/3; samples
    # r < 0.5 give 1/2 (50), r = 0.5 gives 1/3, r > 0.5 give 0: AP = (25 + 1/3) / 101.
    gt = boxes(CENTERS[:2], gt=True)
    dts = boxes([[40.0, 20.0, 0.0], CENTERS[0], CENTERS[1]], scores=[0.9, 0.8, 0.7])
    m = evaluate_detections(dts, gt, NO_ROI)
    assert m.per_class["REGULAR_VEHICLE"].ap_per_threshold == pytest.approx(((25 + 1 / 3) / 101,) * 4)


def test_range_samples_and_empty_detections() -> None:
    gt = pd.concat([boxes(CENTERS, gt=True), boxes([[60.0, 0.0, 0.0]], gt=True)])  # the 4th is beyond 50 m
    m = evaluate_detections(boxes(CENTERS), gt, NO_ROI)
    assert m.per_class["REGULAR_VEHICLE"].num_gt == 3 and m.cds == 1.0
    # detections of a sample outside the evaluated set are ignored
    extra = boxes([[5.0, 5.0, 0.0]], timestamp_ns=7)
    m = evaluate_detections(
        pd.concat([boxes(CENTERS), extra]), gt, NO_ROI, samples=[("log-a", 1_000_000_000)]
    )
    assert m.cds == 1.0 and m.num_samples == 1
    m = evaluate_detections(boxes([]), gt, NO_ROI)
    assert m.map == 0.0 and m.cds == 0.0 and m.per_class["REGULAR_VEHICLE"].num_dt == 0


def test_roi_needs_the_dataset_directory() -> None:
    with pytest.raises(InvalidArgument, match="dataset_dir"):
        evaluate_detections(boxes(CENTERS), boxes(CENTERS, gt=True), DetectionEvalConfig(roi=True))


@pytest.fixture(scope="module")
def fixture_gt() -> pd.DataFrame:
    reader = fixture_reader()
    return boxes_to_gt_frame((s, reader.boxes(*s)) for s in FIXTURE_SAMPLES)  # type: ignore[misc]


def _identity(gt: pd.DataFrame) -> pd.DataFrame:
    """The evaluated ground truth as detections (boxes without LiDAR points are never evaluated)."""
    dts = gt.loc[gt["num_interior_pts"] > 0].drop(columns=["num_interior_pts"]).copy()
    dts["score"] = np.linspace(1.0, 0.1, len(dts))
    return dts


def test_fixture_ground_truth_against_itself_with_roi(fixture_gt: pd.DataFrame) -> None:
    split_dir = FIXTURE_ROOT / FIXTURE_SPLIT
    with_roi = evaluate_detections(_identity(fixture_gt), fixture_gt, DetectionEvalConfig(), split_dir)
    without = evaluate_detections(_identity(fixture_gt), fixture_gt, NO_ROI)
    for m in (with_roi, without):
        assert m.cds == 1.0 and m.map == 1.0 and m.mate == 0.0
        assert all(m.per_class[c].cds == 1.0 for c in m.averaged_categories)
        assert m.official_average["CDS"] == pytest.approx(round(len(m.averaged_categories) / 26, 3))
    assert {"REGULAR_VEHICLE", "PEDESTRIAN", "BOLLARD"} <= set(with_roi.averaged_categories)
    # the ROI drops boxes outside the map's region of interest, never adds any
    gts_roi = sum(c.num_gt for c in with_roi.per_class.values())
    gts_all = sum(c.num_gt for c in without.per_class.values())
    assert 0 < gts_roi < gts_all


def test_maps_loaded_once_scores_the_same_and_loads_each_log_set_once(
    fixture_gt: pd.DataFrame, monkeypatch: pytest.MonkeyPatch
) -> None:
    from av2.evaluation.detection import eval as av2_eval

    split_dir = FIXTURE_ROOT / FIXTURE_SPLIT
    dts = _identity(fixture_gt)
    dts["tx_m"] = dts["tx_m"] + 0.7  # not a perfect score: the ROI and the matching both matter
    alone = evaluate_detections(dts, fixture_gt, DetectionEvalConfig(), split_dir)
    loads: list[tuple[str, ...]] = []
    real = av2_eval.load_mapped_avm_and_egoposes

    def counting(ids: list[str], dataset_dir: Path) -> object:
        loads.append(tuple(ids))
        return real(ids, dataset_dir)

    monkeypatch.setattr(av2_eval, "load_mapped_avm_and_egoposes", counting)
    with maps_loaded_once():
        twice = [evaluate_detections(dts, fixture_gt, DetectionEvalConfig(), split_dir) for _ in range(2)]
    assert len(loads) == 1 and av2_eval.load_mapped_avm_and_egoposes is counting  # and put back
    for m in twice:
        assert (m.cds, m.map, m.mate, m.maoe) == (alone.cds, alone.map, alone.mate, alone.maoe)
        assert {c: (v.ap, v.num_gt) for c, v in m.per_class.items()} == {
            c: (v.ap, v.num_gt) for c, v in alone.per_class.items()
        }
    evaluate_detections(dts, fixture_gt, DetectionEvalConfig(), split_dir)
    assert len(loads) == 2  # outside the block, every call loads again


def test_fixture_translation_by_one_metre(fixture_gt: pd.DataFrame) -> None:
    dts = _identity(fixture_gt)
    dts["tx_m"] = dts["tx_m"] + 1.0
    m = evaluate_detections(dts, fixture_gt, NO_ROI)
    evaluated = fixture_gt.loc[fixture_gt["num_interior_pts"] > 0]
    checked = 0
    for category in m.averaged_categories:
        rows = evaluated.loc[evaluated["category"] == category]
        isolated = True
        for _, sweep in rows.groupby("timestamp_ns"):
            xyz = sweep.loc[:, ["tx_m", "ty_m", "tz_m"]].to_numpy()
            d = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1) + np.eye(len(xyz)) * 1e9
            moved = np.linalg.norm(xyz + np.array([1.0, 0.0, 0.0]), axis=1)
            near_edge = np.any(np.abs(np.linalg.norm(xyz, axis=1) - 50) < 1.5) or np.any(moved >= 50)
            isolated &= bool(d.min() > 2.5 and not near_edge)
        if not isolated:
            continue
        c = m.per_class[category]
        assert c.ate == pytest.approx(1.0), category
        assert c.ap_per_threshold[0] == 0.0 and c.ap_per_threshold[2:] == (1.0, 1.0), category
        checked += 1
    assert checked >= 1
    assert 0.8 < m.mate <= 1.0 + 1e-9
    assert m.map <= 0.75 + 1e-9 and m.cds < 0.75


def test_detections_of_a_log_without_ground_truth_count_with_roi(
    tmp_path: Path, fixture_gt: pd.DataFrame
) -> None:
    # A second log (a copy of the fixture under another id): av2 would load no ROI map for it and fail.
    split_dir = tmp_path / "split"
    other = "00000000-0000-0000-0000-000000000000"
    for log in (LOG_ID, other):
        (split_dir / log).mkdir(parents=True)
        shutil.copytree(FIXTURE_LOG / "map", split_dir / log / "map")
        shutil.copy(FIXTURE_LOG / "city_SE3_egovehicle.feather", split_dir / log)
    dts = _identity(fixture_gt)
    stray = dts.copy()
    stray["log_id"] = other
    stray["score"] = stray["score"] + 1.0  # ranked above every true positive
    samples = {(a, int(b)) for a, b in zip(dts["log_id"], dts["timestamp_ns"], strict=True)}
    samples |= {(other, t) for _, t in samples}
    m = evaluate_detections(pd.concat([dts, stray]), fixture_gt, DetectionEvalConfig(), split_dir, samples)
    clean = evaluate_detections(dts, fixture_gt, DetectionEvalConfig(), split_dir)
    assert clean.map == 1.0
    assert 0.0 < m.map < 0.75  # every class gets as many false positives as true positives, ranked first
    assert sum(c.num_gt for c in m.per_class.values()) == sum(c.num_gt for c in clean.per_class.values())


def test_av2_spawn_pool_gives_the_same_numbers() -> None:
    gt = boxes(CENTERS, gt=True)
    dts = boxes([[x + 0.7, y, z] for x, y, z in CENTERS], scores=[0.3, 0.9, 0.5])
    serial = evaluate_detections(dts, gt, NO_ROI)
    pooled = evaluate_detections(dts, gt, DetectionEvalConfig(roi=False, n_jobs=2))
    assert serial.per_class == pooled.per_class
    assert serial.cds == pooled.cds


def test_boxes_frame_round_trip_keeps_yaw() -> None:
    reader = fixture_reader()
    b = reader.boxes(*FIXTURE_SAMPLES[0])
    assert b is not None
    frame = boxes_frame(*FIXTURE_SAMPLES[0], b)
    qw, qz = frame["qw"].to_numpy(), frame["qz"].to_numpy()
    yaw = 2 * np.arctan2(qz, qw)
    assert np.allclose(np.angle(np.exp(1j * (yaw - b.yaw_rad))), 0.0, atol=1e-9)
