"""AV2 3D detection metrics (CDS, mAP, mATE, mASE, mAOE) from the official `av2` evaluator, traps handled.

The numbers come from `av2.evaluation.detection.eval.evaluate` and `summarize_metrics` unchanged
(greedy centre-distance matching, thresholds 0.5/1/2/4 m, TP errors at 2 m, 101-point interpolated AP,
CDS = AP x mean(1 - ATE/2, 1 - ASE, 1 - AOE/pi)); this module only fixes how they are called:

* **Categories without ground truth.** av2's `AVERAGE_METRICS` is the mean over *all* configured
  categories, those without any evaluated ground-truth box entering with AP 0 / CDS 0 (identity
  detections of one class score CDS 1/26 = 0.038). Here the averages are over the categories with at
  least one evaluated ground-truth box in the evaluated samples; av2's own average is kept in
  `DetectionMetrics.official_average` for reference.
* **The spawn pool.** `evaluate` runs `accumulate` in a `multiprocessing.get_context("spawn").Pool`,
  which re-imports the caller's `__main__` (it must be guarded) and costs seconds per worker. With
  `n_jobs=1` (the default) the same `evaluate` runs with its pool replaced by an in-process one; with
  `n_jobs > 1` av2's spawn pool is used as is.
* **The ROI option.** `eval_only_roi_instances=True` (av2's default, kept) needs the split directory to
  load each log's map and poses; without `dataset_dir` av2 raises a bare ValueError, here an
  `InvalidArgument`. av2 loads maps only for logs that have ground truth, and fails with a KeyError on a
  detection of any other log; such logs get a placeholder ground-truth row that is never evaluated
  (`num_interior_pts = 0`).
* **Range.** `max_range_m = 50` (the paper's protocol), not av2's 150.

Notation:
    M: number of detections.
    G: number of ground-truth boxes.
    C: number of configured categories.
    T: number of affinity thresholds.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import types
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd

from priormap.data.samples import Boxes3D
from priormap.errors import InvalidArgument
from priormap.geometry import yaw_to_quaternions
from priormap_apps.evaluation.curves import PRCurve
from priormap_apps.evaluation.matches import PooledMatches, pooled_matches
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_detections import CUBOID_COLUMNS, DETECTION_COLUMNS

COMPETITION_CATEGORIES: Final = (
    "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS", "CONSTRUCTION_BARREL",
    "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "PEDESTRIAN", "REGULAR_VEHICLE",
    "SCHOOL_BUS", "SIGN", "STOP_SIGN", "STROLLER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER",
    "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER",
)  # fmt: skip
"""av2's `SensorCompetitionCategories` (the 26 evaluated classes), in its order."""

GT_COLUMNS: Final = ("log_id", "timestamp_ns", "category", *CUBOID_COLUMNS, "num_interior_pts")
METRIC_NAMES: Final = ("AP", "ATE", "ASE", "AOE", "CDS")

_POOL_LOCK = threading.Lock()


@dataclass(frozen=True)
class DetectionEvalConfig:
    """How detections are scored (av2 `DetectionCfg` fields, with the paper's 50 m range).

    Attributes:
        max_range_m: boxes whose centre is this far from the ego (3D norm, strict) are not evaluated.
        categories: evaluated categories.
        roi: keep only boxes with a corner in the map's region of interest (av2's default; needs the
            split directory).
        affinity_thresholds_m: centre-distance thresholds of AP.
        tp_threshold_m: the threshold at which TP errors are measured (must be one of the above).
        max_num_dts_per_category: detections kept per sweep and category, by score.
        n_jobs: 1 runs av2's `evaluate` in process; more uses av2's spawn pool of that size.
    """

    max_range_m: float = 50.0
    categories: tuple[str, ...] = COMPETITION_CATEGORIES
    roi: bool = True
    affinity_thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    tp_threshold_m: float = 2.0
    max_num_dts_per_category: int = 100
    n_jobs: int = 1

    def __post_init__(self) -> None:
        if not self.max_range_m > 0:
            raise InvalidArgument("max_range_m", f"must be positive, got {self.max_range_m}")
        if not self.categories or len(set(self.categories)) != len(self.categories):
            raise InvalidArgument("categories", "must be a non-empty list without repeats")
        if self.tp_threshold_m not in self.affinity_thresholds_m:
            raise InvalidArgument("tp_threshold_m", f"{self.tp_threshold_m} is not an affinity threshold")
        if list(self.affinity_thresholds_m) != sorted(self.affinity_thresholds_m):
            raise InvalidArgument("affinity_thresholds_m", "must be increasing")
        if self.affinity_thresholds_m[len(self.affinity_thresholds_m) // 2] != self.tp_threshold_m:
            # av2 measures TP errors at the middle threshold, whatever `tp_threshold_m` says.
            raise InvalidArgument(
                "tp_threshold_m", "must be the middle affinity threshold (av2 uses that one)"
            )
        if self.n_jobs < 1:
            raise InvalidArgument("n_jobs", f"must be >= 1, got {self.n_jobs}")

    def av2_config(self, dataset_dir: Path | None) -> Any:
        """The `av2.evaluation.detection.utils.DetectionCfg` of this configuration."""
        from av2.evaluation.detection.utils import DetectionCfg

        return DetectionCfg(
            affinity_thresholds_m=tuple(self.affinity_thresholds_m),
            categories=tuple(self.categories),
            dataset_dir=dataset_dir,
            eval_only_roi_instances=self.roi,
            max_num_dts_per_category=self.max_num_dts_per_category,
            max_range_m=self.max_range_m,
            tp_threshold_m=self.tp_threshold_m,
        )


@dataclass(frozen=True)
class ClassDetectionMetrics:
    """av2 metrics of one category.

    Attributes:
        ap: mean of `ap_per_threshold`.
        ate: mean centre distance of the TPs at `tp_threshold_m` (2.0 when none).
        ase: mean 1 - aligned IoU of the TPs (1.0 when none).
        aoe: mean absolute yaw error of the TPs, rad (pi when none).
        cds: ap x mean(1 - ate / 2, 1 - ase, 1 - aoe / pi).
        ap_per_threshold: (T,) AP at each affinity threshold.
        num_gt: evaluated ground-truth boxes.
        num_dt: evaluated detections.
    """

    ap: float
    ate: float
    ase: float
    aoe: float
    cds: float
    ap_per_threshold: tuple[float, ...]
    num_gt: int
    num_dt: int

    def to_json(self) -> dict[str, Any]:
        """A JSON object (NaN as null)."""
        return {
            "AP": _num(self.ap),
            "ATE": _num(self.ate),
            "ASE": _num(self.ase),
            "AOE": _num(self.aoe),
            "CDS": _num(self.cds),
            "AP_per_threshold": [_num(v) for v in self.ap_per_threshold],
            "num_gt": self.num_gt,
            "num_dt": self.num_dt,
        }


@dataclass(frozen=True)
class DetectionMetrics:
    """Detection results of one evaluation.

    Attributes:
        cds, map, mate, mase, maoe: means over `averaged_categories` (NaN when that is empty).
        per_class: metrics of every configured category.
        averaged_categories: the categories with at least one evaluated ground-truth box.
        official_average: av2's `AVERAGE_METRICS` row (mean over all configured categories, rounded).
        num_samples: evaluated samples.
        pr_curves: per averaged category, the PR curve at `tp_threshold_m`.
        config: the configuration used.
        pooled: all categories pooled, per threshold (None when nothing was evaluated).
    """

    cds: float
    map: float
    mate: float
    mase: float
    maoe: float
    per_class: Mapping[str, ClassDetectionMetrics]
    averaged_categories: tuple[str, ...]
    official_average: Mapping[str, float]
    num_samples: int
    pr_curves: Mapping[str, PRCurve] = field(default_factory=dict)
    config: DetectionEvalConfig = field(default_factory=DetectionEvalConfig)
    pooled: PooledMatches | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON object of the summary and per-class metrics (NaN as null, no PR curves)."""
        return {
            "CDS": _num(self.cds),
            "mAP": _num(self.map),
            "mATE": _num(self.mate),
            "mASE": _num(self.mase),
            "mAOE": _num(self.maoe),
            "averaged_categories": list(self.averaged_categories),
            "official_average_all_categories": {k: _num(v) for k, v in self.official_average.items()},
            "num_samples": self.num_samples,
            "per_class": {k: v.to_json() for k, v in self.per_class.items()},
            "config": {
                "max_range_m": self.config.max_range_m,
                "roi": self.config.roi,
                "affinity_thresholds_m": list(self.config.affinity_thresholds_m),
                "tp_threshold_m": self.config.tp_threshold_m,
                "max_num_dts_per_category": self.config.max_num_dts_per_category,
                "categories": list(self.config.categories),
            },
            "pooled": None if self.pooled is None else self.pooled.to_json(),
        }


def _num(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


# ------------------------------------------------------------------------------------------ tables


def boxes_to_gt_frame(samples: Iterable[tuple[SampleId, Boxes3D]]) -> pd.DataFrame:
    """The av2 ground-truth table (`GT_COLUMNS`) of boxes read by the data layer.

    `Boxes3D` keeps the heading only, so the quaternion is rebuilt from the yaw (AV2 annotations are
    yaw-only rotations: qx = qy = 0).
    """
    frames = []
    for (log_id, timestamp_ns), boxes in samples:
        quat = yaw_to_quaternions(boxes.yaw_rad)
        n = len(boxes)
        frames.append(
            pd.DataFrame(
                {
                    "log_id": pd.Series([log_id] * n, dtype=object),
                    "timestamp_ns": np.full(n, int(timestamp_ns), dtype=np.int64),
                    "category": pd.Series(list(boxes.category), dtype=object),
                    "tx_m": boxes.center_m[:, 0],
                    "ty_m": boxes.center_m[:, 1],
                    "tz_m": boxes.center_m[:, 2],
                    "length_m": boxes.size_lwh_m[:, 0],
                    "width_m": boxes.size_lwh_m[:, 1],
                    "height_m": boxes.size_lwh_m[:, 2],
                    "qw": quat[:, 0],
                    "qx": quat[:, 1],
                    "qy": quat[:, 2],
                    "qz": quat[:, 3],
                    "num_interior_pts": boxes.num_interior_pts.astype(np.int64),
                }
            )
        )
    if not frames:
        return _empty_frame(GT_COLUMNS)
    return pd.concat(frames, ignore_index=True)


def _empty_frame(columns: Sequence[str]) -> pd.DataFrame:
    dtypes = {"log_id": object, "category": object, "timestamp_ns": np.int64, "num_interior_pts": np.int64}
    return pd.DataFrame({c: pd.Series([], dtype=dtypes.get(c, np.float64)) for c in columns})


def _canonical(frame: pd.DataFrame, columns: Sequence[str], name: str) -> pd.DataFrame:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InvalidArgument(f"{name}:{missing[0]}", "missing column")
    out = frame.loc[:, list(columns)].copy().reset_index(drop=True)
    out["log_id"] = out["log_id"].astype(str).astype(object)
    out["category"] = out["category"].astype(str).astype(object)
    out["timestamp_ns"] = out["timestamp_ns"].to_numpy(dtype=np.int64)
    for column in columns:
        if column not in ("log_id", "category", "timestamp_ns", "num_interior_pts"):
            out[column] = out[column].to_numpy(dtype=np.float64)
    if "num_interior_pts" in columns:
        out["num_interior_pts"] = out["num_interior_pts"].to_numpy(dtype=np.int64)
    return out


def _restrict(frame: pd.DataFrame, samples: set[SampleId]) -> pd.DataFrame:
    keep = [(log, int(ts)) in samples for log, ts in zip(frame["log_id"], frame["timestamp_ns"], strict=True)]
    return frame.loc[np.asarray(keep, dtype=bool)].reset_index(drop=True)


# ------------------------------------------------------------------------------------------ the pool


class _InProcessPool:
    """Stands in for `multiprocessing.Pool` inside av2's `evaluate`: `starmap` in this process."""

    def __init__(self, processes: int | None = None) -> None:
        del processes

    def __enter__(self) -> _InProcessPool:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def starmap(self, function: Callable[..., Any], iterable: Iterable[Sequence[Any]]) -> list[Any]:
        return list(itertools.starmap(function, iterable))


@contextlib.contextmanager
def _in_process_pool(module: types.ModuleType) -> Iterator[None]:
    """Swap `module.mp` (av2's multiprocessing import) for a shim whose spawn pool runs in process."""
    shim = types.SimpleNamespace(get_context=lambda method: types.SimpleNamespace(Pool=_InProcessPool))
    with _POOL_LOCK:
        # getattr/setattr: `mp` is av2's module attribute, unknown to mypy (av2 is untyped).
        original = getattr(module, "mp")  # noqa: B009  # see above
        setattr(module, "mp", shim)  # noqa: B010  # see above
        try:
            yield
        finally:
            setattr(module, "mp", original)  # noqa: B010  # see above


_MAPS_LOCK = threading.Lock()


@contextlib.contextmanager
def maps_loaded_once() -> Iterator[None]:
    """Within the block, av2's `evaluate` loads a set of logs' maps and poses once, not at every call.

    It loads them (ROI rasters built) at each call; scoring several runs on the same samples, as a
    report does, repeats the same load per run. One set is kept at a time, for the block only.
    """
    from av2.evaluation.detection import eval as av2_eval

    original = getattr(av2_eval, "load_mapped_avm_and_egoposes")  # noqa: B009  # av2 is untyped
    kept: dict[tuple[str, tuple[str, ...]], Any] = {}

    def load(log_ids: list[str], dataset_dir: Path) -> Any:
        key = (str(dataset_dir), tuple(log_ids))
        if key not in kept:
            kept.clear()
            kept[key] = original(log_ids, dataset_dir)
        return kept[key]

    with _MAPS_LOCK:
        setattr(av2_eval, "load_mapped_avm_and_egoposes", load)  # noqa: B010  # see above
        try:
            yield
        finally:
            setattr(av2_eval, "load_mapped_avm_and_egoposes", original)  # noqa: B010  # see above


def _run_av2(
    dts: pd.DataFrame, gts: pd.DataFrame, cfg: Any, n_jobs: int
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    from av2.evaluation.detection import eval as av2_eval

    if n_jobs > 1:
        return av2_eval.evaluate(dts, gts, cfg, n_jobs=n_jobs)  # type: ignore[no-any-return]  # av2 is untyped
    with _in_process_pool(av2_eval):
        return av2_eval.evaluate(dts, gts, cfg, n_jobs=1)  # type: ignore[no-any-return]  # av2 is untyped


# ------------------------------------------------------------------------------------------ metrics


def _class_curves(
    dts: pd.DataFrame, category: str, thresholds: Sequence[float], num_gt: int, num_recall_samples: int
) -> tuple[list[float], dict[float, PRCurve]]:
    """AP per threshold and raw PR curves of one category, as av2's `summarize_metrics` ranks them."""
    from av2.evaluation.detection.utils import compute_average_precision

    recall_samples = np.linspace(0, 1, num_recall_samples, endpoint=True)
    selected = dts.loc[(dts["category"] == category) & dts["is_evaluated"].astype(bool)]
    ranked = selected.sort_values(by="score", ascending=False, kind="stable").reset_index(drop=True)
    aps: list[float] = []
    curves: dict[float, PRCurve] = {}
    for threshold in thresholds:
        tps = ranked[threshold].astype(bool).to_numpy()
        if num_gt == 0 or len(tps) == 0:
            aps.append(0.0)
            curves[threshold] = PRCurve(np.zeros(0), np.zeros(0), float(threshold))
            continue
        ap, _ = compute_average_precision(tps, recall_samples, num_gt)
        aps.append(float(ap))
        cum_tp = np.cumsum(tps)
        curves[threshold] = PRCurve(
            recall=cum_tp / num_gt,
            precision=cum_tp / np.arange(1, len(tps) + 1),
            threshold_m=float(threshold),
        )
    return aps, curves


def _nan_metrics(config: DetectionEvalConfig, num_samples: int) -> DetectionMetrics:
    nan = float("nan")
    per_class = {
        c: ClassDetectionMetrics(
            0.0, config.tp_threshold_m, 1.0, math.pi, 0.0, (0.0,) * len(config.affinity_thresholds_m), 0, 0
        )
        for c in config.categories
    }
    return DetectionMetrics(nan, nan, nan, nan, nan, per_class, (), {}, num_samples, {}, config)


def evaluate_detections(
    detections: pd.DataFrame,
    ground_truth: pd.DataFrame,
    config: DetectionEvalConfig | None = None,
    dataset_dir: Path | None = None,
    samples: Iterable[SampleId] | None = None,
) -> DetectionMetrics:
    """Score detections against ground truth with the official av2 evaluator.

    Args:
        detections: (M, 14+) table with `DETECTION_COLUMNS` (e.g. `Predictions.detections`).
        ground_truth: (G, 15) table with `GT_COLUMNS` (e.g. `boxes_to_gt_frame`).
        config: scoring configuration.
        dataset_dir: the split directory holding `<log_id>/map` and `<log_id>/city_SE3_egovehicle.feather`;
            required when `config.roi`.
        samples: the evaluated samples; rows of other samples are dropped from both tables (None: the
            samples present in either table).

    Returns:
        The metrics, averaged over the categories with ground truth.

    Raises:
        InvalidArgument: ROI filtering without `dataset_dir`, or a table lacks a column.
    """
    config = config or DetectionEvalConfig()
    if config.roi and dataset_dir is None:
        raise InvalidArgument(
            "dataset_dir",
            "ROI filtering needs the split directory (maps and poses); pass it or set roi=False",
        )
    dts = _canonical(detections, DETECTION_COLUMNS, "detections")
    gts = _canonical(ground_truth, GT_COLUMNS, "ground_truth")
    dts, gts, num_samples = _evaluated_samples(dts, gts, samples)
    if len(gts) == 0:
        return _nan_metrics(config, num_samples)
    if config.roi:
        gts = _with_orphan_placeholders(dts, gts)

    cfg = config.av2_config(Path(dataset_dir) if dataset_dir is not None else None)
    dts_out, gts_out, official = _run_av2(dts, gts, cfg, config.n_jobs)
    evaluated_gts = gts_out.loc[gts_out["is_evaluated"].astype(bool)]
    per_class, curves = _per_class_metrics(dts_out, gts_out, evaluated_gts, config, cfg)
    averaged = tuple(c for c in config.categories if per_class[c].num_gt > 0)
    if not averaged:
        return _nan_metrics(config, num_samples)

    def mean(name: str) -> float:
        return float(np.mean([getattr(per_class[c], name) for c in averaged]))

    return DetectionMetrics(
        cds=mean("cds"),
        map=mean("ap"),
        mate=mean("ate"),
        mase=mean("ase"),
        maoe=mean("aoe"),
        per_class=per_class,
        averaged_categories=averaged,
        official_average={k: float(official.loc["AVERAGE_METRICS", k]) for k in METRIC_NAMES},
        num_samples=num_samples,
        pr_curves=curves,
        config=config,
        pooled=pooled_matches(
            dts_out,
            config.affinity_thresholds_m,
            sum(c.num_gt for c in per_class.values()),
            evaluated_gts.loc[evaluated_gts["category"].isin(config.categories)],
        ),
    )


def _evaluated_samples(
    dts: pd.DataFrame, gts: pd.DataFrame, samples: Iterable[SampleId] | None
) -> tuple[pd.DataFrame, pd.DataFrame, int]:
    """Both tables restricted to `samples`, and the number of samples (None: those in either table)."""
    if samples is not None:
        sample_set = {(str(a), int(b)) for a, b in samples}
        return _restrict(dts, sample_set), _restrict(gts, sample_set), len(sample_set)
    num_samples = len(
        set(zip(dts["log_id"], dts["timestamp_ns"], strict=True))
        | set(zip(gts["log_id"], gts["timestamp_ns"], strict=True))
    )
    return dts, gts, num_samples


def _with_orphan_placeholders(dts: pd.DataFrame, gts: pd.DataFrame) -> pd.DataFrame:
    """Ground truth plus an unevaluated row per log with detections only (av2 loads ROI maps by gt log)."""
    orphan = dts.loc[~dts["log_id"].isin(set(gts["log_id"]))].drop_duplicates("log_id")
    if not len(orphan):
        return gts
    filler = orphan.loc[:, list(GT_COLUMNS[:-1])].copy()
    filler["num_interior_pts"] = 0
    return pd.concat([gts, filler], ignore_index=True)


def _per_class_metrics(
    dts_out: pd.DataFrame,
    gts_out: pd.DataFrame,
    evaluated_gts: pd.DataFrame,
    config: DetectionEvalConfig,
    cfg: Any,
) -> tuple[dict[str, ClassDetectionMetrics], dict[str, PRCurve]]:
    """Every category's metrics, and the PR curve at `tp_threshold_m` of those with ground truth."""
    from av2.evaluation.detection.eval import summarize_metrics

    summary = summarize_metrics(dts_out, gts_out, cfg)  # unrounded, unlike av2's `evaluate`
    evaluated_dts = dts_out.loc[dts_out["is_evaluated"].astype(bool)]
    gt_counts = evaluated_gts["category"].value_counts()
    dt_counts = evaluated_dts["category"].value_counts()

    per_class: dict[str, ClassDetectionMetrics] = {}
    curves: dict[str, PRCurve] = {}
    for category in config.categories:
        num_gt = int(gt_counts.get(category, 0))
        aps, class_curves = _class_curves(
            dts_out, category, config.affinity_thresholds_m, num_gt, cfg.num_recall_samples
        )
        row = summary.loc[category]
        per_class[category] = ClassDetectionMetrics(
            ap=float(row["AP"]),
            ate=float(row["ATE"]),
            ase=float(row["ASE"]),
            aoe=float(row["AOE"]),
            cds=float(row["CDS"]),
            ap_per_threshold=tuple(aps),
            num_gt=num_gt,
            num_dt=int(dt_counts.get(category, 0)),
        )
        if num_gt:
            curves[category] = class_curves[config.tp_threshold_m]
    return per_class, curves
