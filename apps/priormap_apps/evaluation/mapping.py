"""Vectorised-map mAP with the StreamMapNet/MapTracker protocol: Chamfer matching, area under the envelope.

Protocol (`reference/perception.md` §3.2), step by step:

1. Region x in [-30, 30] m, y in [-15, 15] m of the ego (the ground truth is clipped to it by the data
   layer; predictions are taken as given, as in StreamMapNet).
2. Ground truth: each element's (x, y) polyline simplified with shapely `simplify(0.2,
   preserve_topology=True)`; then ground truth and predictions are both resampled to 200 points evenly
   spaced by arc length (`resample_polylines`, the same interpolation as shapely `interpolate`).
3. Chamfer distance of two resampled polylines A, B: (mean over a in A of min_b |a - b| + mean over b in
   B of min_a |a - b|) / 2 (`chamfer_matrix`).
4. Matching, per sample and class, for each threshold t in (0.5, 1.0, 1.5) m: predictions in descending
   score order; each is compared with its nearest ground truth only; it is a TP if that distance is
   <= t and the ground truth is not yet taken, else an FP (`match_sample`).
5. Per class and threshold, all samples' predictions ranked by score: precision and recall after each,
   AP = area under the monotone precision envelope (VOC all-points, `average_precision`).
6. Class AP = mean over the thresholds; mAP = mean over all configured classes.

Where the protocol text leaves a choice open, this module follows StreamMapNet's evaluation code
(`vector_eval.py`, `AP.py`), which computes the published numbers:

- Score order, in matching (step 4) and ranking (step 5), is numpy's default `argsort` of the negated
  scores (an unstable sort), so tied scores come out in the order that sort leaves them, not in input
  order. The array it sorts holds the samples in evaluation order (sorted by log id, then timestamp;
  StreamMapNet's is its annotation file's order), each sample's predictions of the class in table
  order.
- A class without ground truth in the evaluated samples has AP 0 (its recall is 0 throughout) and counts
  in the mAP like any other class; `MapMetrics.classes_without_gt` names such classes.

The ground truth follows StreamMapNet's AV2 code as well (`mapgt.get_ped_crossing_contour`: a crossing
the region edge cuts into a single piece stays open).

Notation:
    N: number of predicted elements (of one sample and class).
    G: number of ground-truth elements.
    K: number of vertices of an input polyline.
    S: number of points after resampling (200).
    T: number of thresholds.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from shapely.geometry import LineString

from priormap.data.samples import MAP_CLASSES
from priormap.errors import InvalidArgument
from priormap.typing import NDArrayBool, NDArrayF64, NDArrayI64
from priormap_apps.evaluation.curves import PRCurve
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_map import MapPredictions

INTERP_NUM: Final = 200
"""Points per polyline for evaluation (StreamMapNet `INTERP_NUM`)."""
PAIR_CHUNK: Final = 32
"""(pred, gt) pairs whose point-distance matrices are computed at once (32 x 200 x 200 x 8 B = 10 MB)."""


@dataclass(frozen=True)
class MapEvalConfig:
    """The map-evaluation protocol.

    Attributes:
        thresholds_m: Chamfer-distance thresholds (0.5/1.0/1.5 for the 60 x 30 m region).
        num_resample: points per polyline after arc-length resampling.
        roi_x_m: region extent along ego x (forward), centred on the ego.
        roi_y_m: region extent along ego y (left).
        simplify_tolerance_m: Douglas-Peucker tolerance applied to the ground truth before resampling.
        classes: evaluated classes (names of `MAP_CLASSES`).
    """

    thresholds_m: tuple[float, ...] = (0.5, 1.0, 1.5)
    num_resample: int = INTERP_NUM
    roi_x_m: float = 60.0
    roi_y_m: float = 30.0
    simplify_tolerance_m: float = 0.2
    classes: tuple[str, ...] = MAP_CLASSES

    def __post_init__(self) -> None:
        if not self.thresholds_m or any(not t > 0 for t in self.thresholds_m):
            raise InvalidArgument("thresholds_m", "need positive thresholds")
        if self.num_resample < 2:
            raise InvalidArgument("num_resample", f"need at least 2 points, got {self.num_resample}")
        unknown = [c for c in self.classes if c not in MAP_CLASSES]
        if unknown or not self.classes:
            raise InvalidArgument("classes", f"must be a non-empty subset of {MAP_CLASSES}, got {unknown}")


# ------------------------------------------------------------------------------------------ geometry


def resample_polylines(polylines: Sequence[NDArrayF64], num_points: int = INTERP_NUM) -> NDArrayF64:
    """Resample polylines to `num_points` points evenly spaced by arc length (shapely `interpolate`).

    Polylines with the same vertex count are processed together. A zero-length polyline becomes
    `num_points` copies of its first vertex.

    Args:
        polylines: P arrays of shape (K, 2), K >= 2 (K may differ between polylines).
        num_points: S.

    Returns:
        (P, S, 2) float64 points.
    """
    out = np.zeros((len(polylines), num_points, 2), dtype=np.float64)
    by_count: dict[int, list[int]] = {}
    for i, line in enumerate(polylines):
        by_count.setdefault(len(line), []).append(i)
    fractions = np.linspace(0.0, 1.0, num_points)
    for count, rows in by_count.items():
        if count < 2:
            raise InvalidArgument("polylines", f"a polyline needs at least 2 vertices, got {count}")
        pts = np.stack([np.asarray(polylines[i], dtype=np.float64) for i in rows])  # (B, K, 2)
        seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # (B, K - 1)
        cum = np.concatenate([np.zeros((len(rows), 1)), np.cumsum(seg, axis=1)], axis=1)  # (B, K)
        target = fractions[None, :] * cum[:, -1:]  # (B, S)
        # Segment holding each target: the last vertex whose arc length is <= target, capped at K - 2.
        index = (cum[:, None, :] <= target[:, :, None]).sum(axis=-1) - 1  # (B, S)
        index = np.clip(index, 0, count - 2)
        start = np.take_along_axis(cum, index, axis=1)  # (B, S)
        length = np.take_along_axis(seg, index, axis=1)  # (B, S)
        t = np.divide(target - start, length, out=np.zeros_like(target), where=length > 0)
        t = np.clip(t, 0.0, 1.0)[..., None]  # (B, S, 1)
        p0 = np.take_along_axis(pts, index[..., None], axis=1)  # (B, S, 2)
        p1 = np.take_along_axis(pts, index[..., None] + 1, axis=1)  # (B, S, 2)
        out[rows] = p0 + t * (p1 - p0)
    return out


def _bbox_gap(a: NDArrayF64, b: NDArrayF64) -> NDArrayF64:
    """(N, G) distance between the axis-aligned boxes of (N, S, 2) and (G, S, 2) polylines."""
    a_lo, a_hi = a.min(axis=1), a.max(axis=1)  # (N, 2)
    b_lo, b_hi = b.min(axis=1), b.max(axis=1)  # (G, 2)
    gap = np.maximum(0.0, np.maximum(a_lo[:, None] - b_hi[None], b_lo[None] - a_hi[:, None]))  # (N, G, 2)
    out: NDArrayF64 = np.linalg.norm(gap, axis=-1)
    return out


def chamfer_matrix(pred: NDArrayF64, gt: NDArrayF64, max_distance_m: float = math.inf) -> NDArrayF64:
    """Chamfer distances between every predicted and ground-truth polyline (StreamMapNet definition).

    Pairs whose bounding boxes are more than `max_distance_m` apart cannot have a Chamfer distance
    within it (every point pair is at least that far apart); they are skipped and set to +inf.

    Args:
        pred: (N, S, 2) resampled predictions.
        gt: (G, S, 2) resampled ground truth (S may differ from the predictions').
        max_distance_m: distances above this are not needed exactly.

    Returns:
        (N, G) float64 distances in metres (+inf for skipped pairs).
    """
    out = np.full((len(pred), len(gt)), np.inf)
    if len(pred) == 0 or len(gt) == 0:
        return out
    pi, gi = np.nonzero(_bbox_gap(pred, gt) <= max_distance_m)
    for start in range(0, len(pi), PAIR_CHUNK):
        a = pred[pi[start : start + PAIR_CHUNK]]  # (B, S, 2)
        b = gt[gi[start : start + PAIR_CHUNK]]  # (B, S', 2)
        sq = ((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(axis=-1)  # (B, S, S')
        a_to_b = np.sqrt(sq.min(axis=2)).mean(axis=1)  # (B,)
        b_to_a = np.sqrt(sq.min(axis=1)).mean(axis=1)  # (B,)
        out[pi[start : start + PAIR_CHUNK], gi[start : start + PAIR_CHUNK]] = 0.5 * (a_to_b + b_to_a)
    return out


# ------------------------------------------------------------------------------------------ matching


def match_sample(distance: NDArrayF64, scores: NDArrayF64, thresholds_m: Sequence[float]) -> NDArrayBool:
    """TP flags of one sample's predictions of one class (StreamMapNet `instance_match`).

    Args:
        distance: (N, G) Chamfer distances.
        scores: (N,) prediction scores.
        thresholds_m: T thresholds.

    Returns:
        (T, N) booleans, in the input order of the predictions: True for a TP at that threshold.
    """
    n, g = distance.shape
    tp = np.zeros((len(thresholds_m), n), dtype=bool)
    if n == 0 or g == 0:
        return tp
    nearest = distance.argmin(axis=1)  # (N,): the first nearest on ties, as numpy's argmax there
    nearest_d = distance[np.arange(n), nearest]  # (N,)
    order = np.argsort(-scores)  # numpy's default sort: ties as StreamMapNet's `instance_match` leaves them
    for k, threshold in enumerate(thresholds_m):
        covered = np.zeros(g, dtype=bool)
        for i in order:
            if nearest_d[i] <= threshold and not covered[nearest[i]]:
                covered[nearest[i]] = True
                tp[k, i] = True
    return tp


def average_precision(tp_ranked: NDArrayBool, num_gt: int) -> tuple[float, NDArrayF64, NDArrayF64]:
    """VOC all-points AP ('area' mode) of ranked TP flags.

    Recall r_i = TP_i / G and precision p_i = TP_i / i after the first i predictions; the envelope
    p*(r) = max over r' >= r of p(r'), with (0, 0) and (1, 0) appended as sentinels; AP is the sum of
    (r_{i+1} - r_i) p*_{i+1} over the points where recall changes.

    Args:
        tp_ranked: (N,) TP flags in descending score order.
        num_gt: G (AP is 0 when G is 0).

    Returns:
        (AP, recall (N,), precision (N,)).
    """
    cum_tp = np.cumsum(tp_ranked, dtype=np.float64)  # (N,)
    ranks = np.arange(1, len(tp_ranked) + 1, dtype=np.float64)
    recall = cum_tp / max(num_gt, 1)
    precision = cum_tp / np.maximum(ranks, np.finfo(np.float64).eps)
    if num_gt == 0 or len(tp_ranked) == 0:
        return 0.0, recall, precision
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # the envelope
    change = np.flatnonzero(mrec[1:] != mrec[:-1])
    ap = float(np.sum((mrec[change + 1] - mrec[change]) * mpre[change + 1]))
    return ap, recall, precision


# ------------------------------------------------------------------------------------------ inputs


@dataclass(frozen=True)
class MapGroundTruth:
    """The resampled ground truth of one sample.

    Attributes:
        points_m: (G, S, 2) float64 resampled polylines, ego frame.
        labels: (G,) int64 indices into `MAP_CLASSES`.
    """

    points_m: NDArrayF64
    labels: NDArrayI64

    def __post_init__(self) -> None:
        if self.points_m.ndim != 3 or self.points_m.shape[2] != 2 or len(self.labels) != len(self.points_m):
            raise InvalidArgument("points_m", f"expected (G, S, 2) with G labels, got {self.points_m.shape}")

    @classmethod
    def from_polylines(
        cls, polylines: Sequence[NDArrayF64], labels: Sequence[int], config: MapEvalConfig | None = None
    ) -> MapGroundTruth:
        """Resample already-simplified (K, 2) polylines (e.g. hand-made ground truth)."""
        config = config or MapEvalConfig()
        return cls(resample_polylines(polylines, config.num_resample), np.asarray(labels, dtype=np.int64))

    @classmethod
    def from_geometries(
        cls, geometries: Mapping[str, Iterable[LineString]], config: MapEvalConfig | None = None
    ) -> MapGroundTruth:
        """Protocol step 2 for the data layer's shapely elements (`mapgt.extract_map_geometries`).

        Each line keeps (x, y), is simplified by `simplify_tolerance_m` (topology preserved) and
        resampled; zero-length elements are dropped.
        """
        config = config or MapEvalConfig()
        polylines: list[NDArrayF64] = []
        labels: list[int] = []
        for label, name in enumerate(MAP_CLASSES):
            for line in geometries.get(name, ()):
                flat = LineString(np.asarray(line.coords, dtype=np.float64)[:, :2])
                if config.simplify_tolerance_m > 0:
                    flat = flat.simplify(config.simplify_tolerance_m, preserve_topology=True)
                if flat.length <= 0:
                    continue
                polylines.append(np.asarray(flat.coords, dtype=np.float64))
                labels.append(label)
        if not polylines:
            return cls(np.zeros((0, config.num_resample, 2)), np.zeros(0, dtype=np.int64))
        return cls.from_polylines(polylines, labels, config)


# ------------------------------------------------------------------------------------------ metrics


@dataclass(frozen=True)
class MapMetrics:
    """Map-evaluation results.

    Attributes:
        map: mean of the class APs over `averaged_classes`.
        ap: class name -> AP (mean over thresholds).
        ap_per_threshold: class name -> (T,) AP at each threshold.
        num_gt: class name -> ground-truth elements.
        num_pred: class name -> predicted elements.
        averaged_classes: the classes the mean runs over: every configured class.
        classes_without_gt: configured classes without ground truth (AP 0, counted in the mean).
        num_samples: evaluated samples.
        pr_curves: (class name, threshold) -> PR curve.
        config: the protocol used.
    """

    map: float
    ap: Mapping[str, float]
    ap_per_threshold: Mapping[str, tuple[float, ...]]
    num_gt: Mapping[str, int]
    num_pred: Mapping[str, int]
    averaged_classes: tuple[str, ...]
    classes_without_gt: tuple[str, ...]
    num_samples: int
    pr_curves: Mapping[tuple[str, float], PRCurve] = field(default_factory=dict)
    config: MapEvalConfig = field(default_factory=MapEvalConfig)

    def to_json(self) -> dict[str, Any]:
        """A JSON object (NaN as null, no PR curves)."""
        return {
            "mAP": None if math.isnan(self.map) else self.map,
            "AP": dict(self.ap),
            "AP_per_threshold": {k: list(v) for k, v in self.ap_per_threshold.items()},
            "num_gt": dict(self.num_gt),
            "num_pred": dict(self.num_pred),
            "averaged_classes": list(self.averaged_classes),
            "classes_without_gt": list(self.classes_without_gt),
            "num_samples": self.num_samples,
            "config": {
                "thresholds_m": list(self.config.thresholds_m),
                "num_resample": self.config.num_resample,
                "roi_x_m": self.config.roi_x_m,
                "roi_y_m": self.config.roi_y_m,
                "simplify_tolerance_m": self.config.simplify_tolerance_m,
            },
        }


@dataclass(frozen=True)
class SampleMatches:
    """Protocol steps 2 to 4 for one sample and class: what step 5 ranks across samples.

    Attributes:
        scores: (N,) scores of the sample's predictions of the class.
        flags: (T, N) TP flags per threshold, in the order of `scores`.
        num_gt: ground-truth elements of the class in the sample.
    """

    scores: NDArrayF64
    flags: NDArrayBool
    num_gt: int


def match_samples(
    predictions: MapPredictions,
    ground_truth: Mapping[SampleId, MapGroundTruth],
    evaluated: Sequence[SampleId],
    config: MapEvalConfig,
) -> dict[str, list[SampleMatches]]:
    """Class name -> the matches of each evaluated sample, in the order of `evaluated`."""
    thresholds = tuple(config.thresholds_m)
    class_index = {name: MAP_CLASSES.index(name) for name in config.classes}
    groups = predictions.group_by_sample()
    no_flags = np.zeros((len(thresholds), 0), dtype=bool)
    matches: dict[str, list[SampleMatches]] = {c: [] for c in config.classes}
    for sample in evaluated:
        gt = ground_truth[sample]
        rows = groups.get(sample, np.zeros(0, dtype=np.int64))
        pred_labels = predictions.label[rows]
        for name, label in class_index.items():
            gt_points = gt.points_m[gt.labels == label]
            mine = rows[pred_labels == label]
            if len(mine) == 0:
                matches[name].append(SampleMatches(np.zeros(0), no_flags, len(gt_points)))
                continue
            pred_points = resample_polylines([predictions.points_m[i] for i in mine], config.num_resample)
            distance = chamfer_matrix(pred_points, gt_points, max(thresholds))
            sample_scores = predictions.score[mine]
            flags = match_sample(distance, sample_scores, thresholds)
            matches[name].append(SampleMatches(sample_scores, flags, len(gt_points)))
    return matches


def rank_and_score(
    matches: Sequence[SampleMatches], thresholds_m: Sequence[float]
) -> tuple[tuple[float, ...], int, int, list[PRCurve]]:
    """Protocol step 5 for one class: (AP per threshold, ground-truth count, prediction count, curves).

    A sample listed twice counts twice (as in a bootstrap resample).
    """
    num_gt = sum(m.num_gt for m in matches)
    scores = np.concatenate([m.scores for m in matches]) if matches else np.zeros(0)
    flags = (
        np.concatenate([m.flags for m in matches], axis=1)
        if matches
        else np.zeros((len(thresholds_m), 0), dtype=bool)
    )
    order = np.argsort(-scores)  # numpy's default sort: ties as StreamMapNet's ranking leaves them
    values, curves = [], []
    for k, threshold in enumerate(thresholds_m):
        value, recall, precision = average_precision(flags[k, order], num_gt)
        values.append(value)
        curves.append(PRCurve(recall, precision, float(threshold)))
    return tuple(values), num_gt, len(scores), curves


def mean_ap(ap: Mapping[str, float]) -> float:
    """Protocol step 6: the mAP, the mean of the class APs, a class without ground truth counting as 0."""
    return float(np.mean(list(ap.values())))


def evaluate_map(
    predictions: MapPredictions,
    ground_truth: Mapping[SampleId, MapGroundTruth],
    config: MapEvalConfig | None = None,
    samples: Iterable[SampleId] | None = None,
) -> MapMetrics:
    """Score map predictions with the StreamMapNet/MapTracker protocol.

    Args:
        predictions: the predicted elements (any number of points each; resampled here).
        ground_truth: resampled ground truth of every evaluated sample.
        config: protocol.
        samples: the evaluated samples (None: every sample of `ground_truth`); predictions of other
            samples are ignored; a sample without predictions contributes false negatives.

    Returns:
        The metrics.

    Raises:
        InvalidArgument: an evaluated sample has no ground truth entry.
    """
    config = config or MapEvalConfig()
    evaluated = sorted(ground_truth) if samples is None else sorted({(str(a), int(b)) for a, b in samples})
    missing = [s for s in evaluated if s not in ground_truth]
    if missing:
        raise InvalidArgument("ground_truth", f"no ground truth for sample {missing[0]}")
    thresholds = tuple(config.thresholds_m)
    matches = match_samples(predictions, ground_truth, evaluated, config)

    ap: dict[str, float] = {}
    ap_per_threshold: dict[str, tuple[float, ...]] = {}
    num_gt: dict[str, int] = {}
    num_pred: dict[str, int] = {}
    curves: dict[tuple[str, float], PRCurve] = {}
    for name in config.classes:
        values, num_gt[name], num_pred[name], class_curves = rank_and_score(matches[name], thresholds)
        for threshold, curve in zip(thresholds, class_curves, strict=True):
            curves[(name, threshold)] = curve
        ap_per_threshold[name] = values
        ap[name] = float(np.mean(values))
    return MapMetrics(
        map=mean_ap(ap),
        ap=ap,
        ap_per_threshold=ap_per_threshold,
        num_gt=num_gt,
        num_pred=num_pred,
        averaged_classes=tuple(config.classes),
        classes_without_gt=tuple(c for c in config.classes if num_gt[c] == 0),
        num_samples=len(evaluated),
        pr_curves=curves,
        config=config,
    )
