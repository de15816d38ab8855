"""Vectorised-map mAP: resampling, Chamfer, matching and AP by hand, and the real fixture's map."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.spatial.distance import cdist
from shapely.geometry import LineString

from priormap.data.mapgt import MapGTConfig, extract_map_geometries, map_polylines
from priormap.data.samples import MAP_CLASSES
from priormap.errors import InvalidArgument
from priormap_apps.evaluation.mapping import (
    MapEvalConfig,
    MapGroundTruth,
    average_precision,
    chamfer_matrix,
    evaluate_map,
    match_sample,
    resample_polylines,
)
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_map import MapPredictions

from .helpers import FIXTURE_SAMPLES, LOG, TS, fixture_reader, map_predictions

DIVIDER = MAP_CLASSES.index("divider")


def _segment(y: float, x0: float = 0.0, x1: float = 10.0) -> np.ndarray:
    return np.array([[x0, y], [x1, y]], dtype=np.float64)


def test_resampling_matches_shapely_interpolate() -> None:
    rng = np.random.default_rng(3)
    lines = [rng.normal(size=(k, 2)) * 8 for k in (2, 3, 20, 20, 57)]
    lines[2][5] = lines[2][4]  # a zero-length segment inside
    ours = resample_polylines(lines, 200)
    for line, got in zip(lines, ours, strict=True):
        geom = LineString(line)
        ref = shapely.get_coordinates(shapely.line_interpolate_point(geom, np.linspace(0, geom.length, 200)))
        assert np.abs(got - ref).max() < 1e-9
    point = resample_polylines([np.array([[1.0, 2.0], [1.0, 2.0]])], 5)
    assert np.all(point == [1.0, 2.0])


def test_chamfer_matches_brute_force_and_skips_only_far_pairs() -> None:
    rng = np.random.default_rng(4)
    pred = resample_polylines([np.cumsum(rng.normal(size=(20, 2)), axis=0) for _ in range(6)], 50)
    gt = resample_polylines([np.cumsum(rng.normal(size=(9, 2)), axis=0) + 3 for _ in range(5)], 60)
    brute = np.array(
        [[0.5 * (cdist(a, b).min(1).mean() + cdist(a, b).min(0).mean()) for b in gt] for a in pred]
    )
    assert np.allclose(chamfer_matrix(pred, gt), brute)
    pruned = chamfer_matrix(pred, gt, max_distance_m=1.5)
    near = brute <= 1.5
    assert np.allclose(pruned[near], brute[near])
    assert np.all(pruned[~near] > 1.5)
    # parallel, equally long segments 0.3 m apart: every point's nearest is 0.3 m away
    assert chamfer_matrix(resample_polylines([_segment(0.3)]), resample_polylines([_segment(0.0)]))[0, 0] == (
        pytest.approx(0.3)
    )


def test_hand_computed_ap_two_gt_threemap_predictions() -> None:
    # GT A: y = 0, GT B: y = 5 (x in [0, 10]). Predictions by score: 0.9 at y = 0.3 (Chamfer 0.3 to A),
    # 0.8 at y = 0.2 (nearest A, already taken), 0.7 at y = 6.2 (Chamfer 1.2 to B).
    # t = 0.5, 1.0: TP FP FP -> recall 1/2 with precision 1 -> AP 0.5.
    # t = 1.5: TP FP TP -> precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1 -> AP = 0.5 * 1 + 0.5 * 2/3 = 5/6.
    gt = {(LOG, TS): MapGroundTruth.from_polylines([_segment(0.0), _segment(5.0)], [DIVIDER, DIVIDER])}
    preds = map_predictions(
        [((LOG, TS), DIVIDER, 0.9, _segment(0.3)), ((LOG, TS), DIVIDER, 0.8, _segment(0.2)),
         ((LOG, TS), DIVIDER, 0.7, _segment(6.2))]
    )  # fmt: skip
    m = evaluate_map(preds, gt)
    assert m.ap_per_threshold["divider"] == pytest.approx((0.5, 0.5, 5 / 6))
    assert m.ap["divider"] == pytest.approx((0.5 + 0.5 + 5 / 6) / 3)
    # StreamMapNet's mean: the two classes without ground truth count as AP 0.
    assert m.classes_without_gt == ("ped_crossing", "boundary") and m.averaged_classes == MAP_CLASSES
    assert m.ap["ped_crossing"] == m.ap["boundary"] == 0.0
    assert m.map == pytest.approx(m.ap["divider"] / 3)
    assert m.num_gt["divider"] == 2 and m.num_pred["divider"] == 3


def test_match_compares_with_the_nearest_gt_only() -> None:
    # Prediction 0 (best score) is nearest to GT 0; prediction 1 is nearest to GT 0 too (taken) -> FP,
    # although GT 1 is within the threshold: StreamMapNet's `instance_match` does not fall back.
    distance = np.array([[0.1, 2.0], [0.2, 0.4]])
    tp = match_sample(distance, np.array([0.9, 0.8]), (0.5, 1.0))
    assert tp.tolist() == [[True, False], [True, False]]
    assert match_sample(distance, np.array([0.9, 0.8]), (0.1,)).tolist() == [[True, False]]  # d <= t


def _mixed_tied_scores(n: int) -> np.ndarray:
    """Scores of three levels, so that numpy's default sort leaves the ties out of input order."""
    scores = np.array([0.5, 0.5, 0.9, 0.2] * n)[:n]
    default, stable = np.argsort(-scores), np.argsort(-scores, kind="stable")
    assert not np.array_equal(default, stable)  # else the tests below could not tell the two apart
    return scores


def test_match_breaks_score_ties_as_numpy_default_argsort() -> None:
    # 10 ground truths, each the nearest of 5 predictions; the first of them in score order takes it.
    scores = _mixed_tied_scores(50)
    owner = np.arange(50) % 10
    distance = np.where(owner[:, None] == np.arange(10)[None, :], 0.1, 5.0)  # (50, 10)
    tp = match_sample(distance, scores, (0.5,))[0]

    def first_in(order: np.ndarray) -> set[int]:
        firsts: dict[int, int] = {}
        for i in order:
            firsts.setdefault(int(owner[i]), int(i))
        return set(firsts.values())

    assert set(np.flatnonzero(tp)) == first_in(np.argsort(-scores))
    assert first_in(np.argsort(-scores)) != first_in(np.argsort(-scores, kind="stable"))


def _voc_ap(tp_ranked: np.ndarray, num_gt: int) -> float:
    """VOC all-points AP, written out point by point."""
    tp = np.cumsum(tp_ranked)
    recall = [0.0, *(tp / num_gt), 1.0]
    precision = [0.0, *(tp / np.arange(1, len(tp) + 1)), 0.0]
    for i in range(len(precision) - 2, -1, -1):
        precision[i] = max(precision[i], precision[i + 1])
    return sum((recall[i + 1] - recall[i]) * precision[i + 1] for i in range(len(recall) - 1))


def test_ranking_breaks_score_ties_as_numpy_default_argsort() -> None:
    # 20 samples, each with one divider and two predictions: one on it (a TP at every threshold) and one
    # 8 m away (an FP). The scores tie across samples; the ranked array lists the samples in sorted
    # order, each sample's predictions in table order.
    samples = [(f"log-{i:02d}", TS) for i in range(20)]
    scores = _mixed_tied_scores(40)
    rows = []
    for k, sample in enumerate(samples):
        rows.append((sample, DIVIDER, float(scores[2 * k]), _segment(0.0)))
        rows.append((sample, DIVIDER, float(scores[2 * k + 1]), _segment(8.0)))
    gt = {s: MapGroundTruth.from_polylines([_segment(0.0)], [DIVIDER]) for s in samples}
    m = evaluate_map(map_predictions(rows), gt)
    is_tp = np.arange(40) % 2 == 0
    expected = _voc_ap(is_tp[np.argsort(-scores)], len(samples))
    assert m.ap_per_threshold["divider"] == pytest.approx((expected,) * 3, abs=1e-12)
    assert expected != pytest.approx(_voc_ap(is_tp[np.argsort(-scores, kind="stable")], len(samples)))


def test_average_precision_area_under_envelope() -> None:
    ap, recall, precision = average_precision(np.array([True, False, True, False]), num_gt=4)
    # recall 1/4, 1/4, 1/2, 1/2; precision 1, 1/2, 2/3, 1/2; envelope 1, 2/3, 2/3, 1/2; area 1/4 + 1/4 * 2/3
    assert ap == pytest.approx(0.25 + 0.25 * 2 / 3)
    assert recall.tolist() == [0.25, 0.25, 0.5, 0.5]
    assert precision.tolist() == pytest.approx([1.0, 0.5, 2 / 3, 0.5])
    assert average_precision(np.array([True]), num_gt=0)[0] == 0.0


@pytest.fixture(scope="module")
def fixture_truth() -> dict[SampleId, MapGroundTruth]:
    reader = fixture_reader()
    return {
        s: MapGroundTruth.from_geometries(
            extract_map_geometries(reader.vector_map(s[0]), reader.city_T_ego(*s), MapGTConfig())
        )
        for s in FIXTURE_SAMPLES
    }


def _truth_asmap_predictions(truth: dict[SampleId, MapGroundTruth], keep_every: int = 1) -> MapPredictions:
    rows = []
    for sample, gt in truth.items():
        for label in range(len(MAP_CLASSES)):
            for points in gt.points_m[gt.labels == label][::keep_every]:
                rows.append((sample, label, 1.0, points))
    return map_predictions(rows)


def test_fixture_ground_truth_against_itself(fixture_truth: dict[SampleId, MapGroundTruth]) -> None:
    m = evaluate_map(_truth_asmap_predictions(fixture_truth), fixture_truth)
    assert m.averaged_classes == MAP_CLASSES  # the fixture's region has all three classes
    assert m.map == pytest.approx(1.0)
    assert all(v == pytest.approx(1.0) for v in m.ap.values())


def test_fixture_class_without_ground_truth_counts_as_zero(
    fixture_truth: dict[SampleId, MapGroundTruth],
) -> None:
    # Ground truth without its ped crossings; the predictions keep them, as false positives.
    ped = MAP_CLASSES.index("ped_crossing")
    no_ped = {
        s: MapGroundTruth(g.points_m[g.labels != ped], g.labels[g.labels != ped])
        for s, g in fixture_truth.items()
    }
    m = evaluate_map(_truth_asmap_predictions(fixture_truth), no_ped)
    assert m.num_gt["ped_crossing"] == 0 and m.num_pred["ped_crossing"] > 0
    assert m.ap == pytest.approx({"ped_crossing": 0.0, "divider": 1.0, "boundary": 1.0})
    assert m.map == pytest.approx(2 / 3)


def test_fixture_model_format_ground_truth_scores_one(fixture_truth: dict[SampleId, MapGroundTruth]) -> None:
    # The data layer's 20-point training targets, as a model would output them, match within 0.5 m.
    reader = fixture_reader()
    rows = []
    for sample in FIXTURE_SAMPLES:
        elements = map_polylines(reader.vector_map(sample[0]), reader.city_T_ego(*sample), MapGTConfig())
        rows += [
            (sample, int(lab), 1.0, p.astype(np.float64))
            for p, lab in zip(elements.points_m, elements.labels, strict=True)
        ]
    m = evaluate_map(map_predictions(rows), fixture_truth)
    assert m.map == pytest.approx(1.0)


def test_fixture_dropping_half_bounds_ap_by_recall(fixture_truth: dict[SampleId, MapGroundTruth]) -> None:
    preds = _truth_asmap_predictions(fixture_truth, keep_every=2)
    m = evaluate_map(preds, fixture_truth)
    for name in MAP_CLASSES:
        kept = int(np.sum(preds.label == MAP_CLASSES.index(name)))
        assert m.ap[name] == pytest.approx(kept / m.num_gt[name])  # precision 1 up to that recall, then 0
    assert 0.4 < m.map < 0.8


def test_fixture_shift_drops_only_the_tight_threshold(fixture_truth: dict[SampleId, MapGroundTruth]) -> None:
    base = _truth_asmap_predictions(fixture_truth)
    shifted = MapPredictions(
        base.log_id,
        base.timestamp_ns,
        base.label,
        base.score,
        tuple(p + np.array([0.0, 0.75]) for p in base.points_m),
    )
    m = evaluate_map(shifted, fixture_truth)
    for name in MAP_CLASSES:
        at_05, at_10, at_15 = m.ap_per_threshold[name]
        assert at_10 == pytest.approx(1.0) and at_15 == pytest.approx(1.0)  # Chamfer <= |shift| = 0.75
        assert at_05 < 1.0
    assert m.map < 1.0


def test_samples_without_predictions_are_false_negatives(
    fixture_truth: dict[SampleId, MapGroundTruth],
) -> None:
    first = FIXTURE_SAMPLES[0]
    only_first = _truth_asmap_predictions({first: fixture_truth[first]})
    m = evaluate_map(only_first, fixture_truth)
    total = sum(len(g.labels) for g in fixture_truth.values())
    assert sum(m.num_gt.values()) == total
    assert m.map < 0.5
    # restricted to the first sample it is perfect again
    assert evaluate_map(only_first, fixture_truth, samples=[first]).map == pytest.approx(1.0)
    with pytest.raises(InvalidArgument, match="no ground truth"):
        evaluate_map(only_first, {}, samples=[first])


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="classes"):
        MapEvalConfig(classes=("lane",))
    with pytest.raises(ValueError, match="thresholds"):
        MapEvalConfig(thresholds_m=())
