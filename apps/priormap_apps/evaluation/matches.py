"""Where evaluated detections land, pooled over categories: hits, near misses and score separation.

Read from av2's own class-aware greedy assignment (the TP flags behind its AP), this separates two
reasons for a low AP: boxes near no object (recall) and scores that do not rank the boxes near one
above the others (separation). `evaluation.detection` attaches it to `DetectionMetrics`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd


def _num(value: float) -> float | None:
    """A float for JSON: NaN becomes null."""
    return None if math.isnan(value) else float(value)


@dataclass(frozen=True)
class PooledMatches:
    """All categories pooled: what the evaluated detections hit, per affinity threshold.

    Built from av2's own class-aware greedy assignment (the TP flags behind its AP), so it separates two
    reasons for a low AP: boxes that are not near any object (recall) and scores that do not rank the
    boxes that are near one above those that are not (`separation`). Two bounds split the misses further:
    `near_same_class` counts the objects with any detection of their class within the threshold, assigned
    or not (above `recall` by the duplicates and assignment conflicts), `near_any_class` those with any
    detection at all (above that by boxes of the wrong class).

    Attributes:
        thresholds_m: (T,) affinity thresholds.
        num_gt: evaluated ground-truth boxes.
        num_dt: evaluated detections.
        true_positives: (T,) detections assigned to a ground-truth box of their class.
        recall: (T,) true positives / num_gt.
        precision: (T,) true positives / num_dt.
        median_score_tp, median_score_fp: (T,) median score of the true and false positives (NaN: none).
        separation: (T,) probability that a true positive outscores a false positive (ties count half;
            0.5: the score says nothing about a hit; NaN without both kinds).
        near_same_class: (T,) share of ground-truth boxes with an evaluated detection of their class whose
            centre is closer than the threshold (av2's 3D centre distance), whatever its score.
        near_any_class: (T,) the same for a detection of any class.
    """

    thresholds_m: tuple[float, ...]
    num_gt: int
    num_dt: int
    true_positives: tuple[int, ...]
    recall: tuple[float, ...]
    precision: tuple[float, ...]
    median_score_tp: tuple[float, ...]
    median_score_fp: tuple[float, ...]
    separation: tuple[float, ...]
    near_same_class: tuple[float, ...] = ()
    near_any_class: tuple[float, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """A JSON object (NaN as null)."""
        return {
            "thresholds_m": list(self.thresholds_m),
            "num_gt": self.num_gt,
            "num_dt": self.num_dt,
            "true_positives": list(self.true_positives),
            "recall": [_num(v) for v in self.recall],
            "precision": [_num(v) for v in self.precision],
            "median_score_tp": [_num(v) for v in self.median_score_tp],
            "median_score_fp": [_num(v) for v in self.median_score_fp],
            "separation": [_num(v) for v in self.separation],
            "near_same_class": [_num(v) for v in self.near_same_class],
            "near_any_class": [_num(v) for v in self.near_any_class],
        }


def score_separation(positive: np.ndarray[Any, Any], negative: np.ndarray[Any, Any]) -> float:
    """P(a positive's score > a negative's), ties half (the Mann-Whitney AUC); NaN if either is empty."""
    if len(positive) == 0 or len(negative) == 0:
        return float("nan")
    ranks = pd.Series(np.concatenate([positive, negative])).rank(method="average").to_numpy()
    rank_sum = float(ranks[: len(positive)].sum())
    return (rank_sum - len(positive) * (len(positive) + 1) / 2) / (len(positive) * len(negative))


def nearest_detections(dts: pd.DataFrame, gts: pd.DataFrame) -> tuple[np.ndarray[Any, Any], ...]:
    """Per ground-truth row, the distance to the nearest detection of its class and of any class.

    Distances are between 3D centres (av2's centre affinity) within the same sweep; inf where the sweep
    has no such detection.

    Args:
        dts: detections with `log_id`, `timestamp_ns`, `tx_m`, `ty_m`, `tz_m`, `category`.
        gts: ground truth with the same columns.

    Returns:
        (G,) same-class and (G,) any-class distances, in the row order of `gts`.
    """
    same = np.full(len(gts), np.inf)
    any_class = np.full(len(gts), np.inf)
    centre = ["tx_m", "ty_m", "tz_m"]
    by_sweep = {key: frame for key, frame in dts.groupby(["log_id", "timestamp_ns"], sort=False)}
    positions = pd.Series(np.arange(len(gts)), index=gts.index)
    for key, frame in gts.groupby(["log_id", "timestamp_ns"], sort=False):
        found = by_sweep.get(key)
        if found is None or len(found) == 0:
            continue
        rows = positions[frame.index].to_numpy()
        d = np.linalg.norm(
            frame[centre].to_numpy(np.float64)[:, None] - found[centre].to_numpy(np.float64)[None], axis=-1
        )  # (g, d)
        any_class[rows] = d.min(axis=1)
        match = frame["category"].to_numpy()[:, None] == found["category"].to_numpy()[None]
        same[rows] = np.where(match, d, np.inf).min(axis=1)
    return same, any_class


def pooled_matches(
    dts: pd.DataFrame, thresholds: Sequence[float], num_gt: int, gts: pd.DataFrame | None = None
) -> PooledMatches:
    """`PooledMatches` of av2's output tables (`is_evaluated` rows, one boolean column per threshold).

    `gts`, the evaluated ground truth of the pooled categories, gives the near-box bounds (else empty).
    """
    evaluated = dts.loc[dts["is_evaluated"].astype(bool)]
    scores = evaluated["score"].to_numpy(dtype=np.float64)
    tps, recall, precision, med_tp, med_fp, separation = [], [], [], [], [], []
    for threshold in thresholds:
        hit = evaluated[threshold].astype(bool).to_numpy()
        count = int(hit.sum())
        tps.append(count)
        recall.append(count / num_gt if num_gt else float("nan"))
        precision.append(count / len(hit) if len(hit) else float("nan"))
        med_tp.append(float(np.median(scores[hit])) if count else float("nan"))
        med_fp.append(float(np.median(scores[~hit])) if count < len(hit) else float("nan"))
        separation.append(score_separation(scores[hit], scores[~hit]))
    near_same: tuple[float, ...] = ()
    near_any: tuple[float, ...] = ()
    if gts is not None:
        same, any_class = nearest_detections(evaluated, gts)

        def share(distance: np.ndarray[Any, Any], threshold: float) -> float:
            return float((distance < threshold).mean()) if len(distance) else float("nan")  # av2: d < t

        near_same = tuple(share(same, t) for t in thresholds)
        near_any = tuple(share(any_class, t) for t in thresholds)
    return PooledMatches(
        tuple(float(t) for t in thresholds),
        num_gt,
        len(evaluated),
        tuple(tps),
        tuple(recall),
        tuple(precision),
        tuple(med_tp),
        tuple(med_fp),
        tuple(separation),
        near_same,
        near_any,
    )
