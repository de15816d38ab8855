"""Whole evaluations: one or more prediction runs on the same samples, overall and per coverage subset."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from priormap.data.av2_reader import AV2Reader
from priormap.errors import InvalidArgument
from priormap_apps.evaluation.coverage import LogTiles, coverage_subsets, tiles_by_log, trajectory_tiles
from priormap_apps.evaluation.detection import (
    DetectionEvalConfig,
    DetectionMetrics,
    evaluate_detections,
    maps_loaded_once,
)
from priormap_apps.evaluation.groundtruth import GroundTruth, read_ground_truth
from priormap_apps.evaluation.mapping import MapEvalConfig, MapMetrics, evaluate_map
from priormap_apps.evaluation.predictions import PredictionMeta, Predictions
from priormap_apps.evaluation.predictions_columns import SampleId

ALL: str = "all"


def overlap_name(k: int) -> str:
    """The subset name of "overlap k"."""
    return f"overlap {k}"


@dataclass(frozen=True)
class EvalSettings:
    """What an evaluation computes.

    Attributes:
        detection: detection protocol.
        mapping: map protocol.
        overlap_ks: the k of the coverage subsets (used when a catalog is given).
    """

    detection: DetectionEvalConfig = field(default_factory=DetectionEvalConfig)
    mapping: MapEvalConfig = field(default_factory=MapEvalConfig)
    overlap_ks: tuple[int, ...] = (1, 2)


@dataclass(frozen=True)
class SettingResult:
    """The metrics of one run on one subset of the samples.

    Attributes:
        run: the run's name (e.g. "predictions", "baseline").
        subset: "all" or "overlap k".
        num_logs: logs in the subset.
        num_samples: samples in the subset.
        detection: detection metrics (None when the run has no detections or the subset is empty).
        mapping: map metrics (None when the run has no map predictions or the subset is empty).
    """

    run: str
    subset: str
    num_logs: int
    num_samples: int
    detection: DetectionMetrics | None
    mapping: MapMetrics | None


@dataclass(frozen=True)
class EvaluationReport:
    """Everything `priormap eval` reports.

    Attributes:
        results: one entry per (subset, run), subsets in order "all", "overlap 1", ...
        runs: run name -> its `meta.json`.
        subsets: subset name -> its logs.
        samples: the evaluated samples (common to all runs).
        notes: remarks for the reader (differing sample sets, logs missing from the catalog, ...).
    """

    results: tuple[SettingResult, ...]
    runs: Mapping[str, PredictionMeta]
    subsets: Mapping[str, tuple[str, ...]]
    samples: tuple[SampleId, ...]
    notes: tuple[str, ...] = ()

    def result(self, run: str, subset: str = ALL) -> SettingResult:
        """The result of `run` on `subset`."""
        for item in self.results:
            if item.run == run and item.subset == subset:
                return item
        raise KeyError((run, subset))


def common_samples(runs: Sequence[tuple[str, Predictions]]) -> tuple[tuple[SampleId, ...], list[str]]:
    """The samples every run covers, and notes on the samples some runs lack."""
    sets = [(name, set(p.sample_ids())) for name, p in runs]
    common = set.intersection(*(s for _, s in sets)) if sets else set()
    notes = [
        f"{name}: {len(s - common)} of its {len(s)} samples are not in every run and are not evaluated"
        for name, s in sets
        if s - common
    ]
    return tuple(sorted(common)), notes


def evaluate_runs(
    runs: Sequence[tuple[str, Predictions]],
    reader: AV2Reader,
    settings: EvalSettings | None = None,
    catalog: Sequence[LogTiles] | None = None,
    samples: Sequence[SampleId] | None = None,
    progress: bool = False,
) -> tuple[EvaluationReport, GroundTruth]:
    """Evaluate each run on the same samples, overall and on the coverage subsets.

    Args:
        runs: (name, predictions) pairs; names must differ.
        reader: the split holding the ground truth.
        settings: protocols and subset ks.
        catalog: (log_id, tiles) of every traversal of the prior map; None skips the coverage subsets.
        samples: the evaluated samples (None: those every run lists).
        progress: progress bars on stderr.

    Returns:
        The report and the ground truth it used (for plots).

    Raises:
        InvalidArgument: no runs, repeated names, or no common samples.
        NotFound: a sample is not in the split or lacks annotations or a pose.
    """
    settings = settings or EvalSettings()
    names = [name for name, _ in runs]
    if not runs or len(set(names)) != len(names):
        raise InvalidArgument("runs", f"need one or more runs with distinct names, got {names}")
    notes: list[str] = []
    if samples is None:
        chosen, notes = common_samples(runs)
    else:
        chosen = tuple(sorted({(str(a), int(b)) for a, b in samples}))
    if not chosen:
        raise InvalidArgument("samples", "no sample is common to every run")

    want_boxes = any(p.detections is not None for _, p in runs)
    want_map = any(p.map_elements is not None for _, p in runs)
    truth = read_ground_truth(reader, chosen, want_boxes, want_map, settings.mapping, progress)

    logs = sorted({log for log, _ in chosen})
    subsets: dict[str, tuple[str, ...]] = {ALL: tuple(logs)}
    if catalog is not None:
        subsets.update(_coverage_subsets(catalog, reader, chosen, logs, settings.overlap_ks, notes))
    report = EvaluationReport(
        results=tuple(_score_subsets(runs, truth, reader, settings, subsets, chosen)),
        runs={name: p.meta for name, p in runs},
        subsets=subsets,
        samples=chosen,
        notes=tuple(notes),
    )
    return report, truth


def _coverage_subsets(
    catalog: Sequence[LogTiles],
    reader: AV2Reader,
    chosen: Sequence[SampleId],
    logs: list[str],
    overlap_ks: Sequence[int],
    notes: list[str],
) -> dict[str, tuple[str, ...]]:
    """The "overlap k" subsets of `logs`; a log not in the catalog gets its trajectory's tiles (noted)."""
    known = tiles_by_log(catalog)
    extra = {}
    for log in logs:
        if log not in known:
            xy = np.stack([reader.city_T_ego(log, ts).translation for lg, ts in chosen if lg == log])
            extra[log] = trajectory_tiles(reader.city_name(log), xy)
    if extra:
        notes.append(
            f"{len(extra)} evaluated logs are not in the map catalog; their tiles are those of their "
            "ego trajectory"
        )
    return {
        overlap_name(k): tuple(sorted(qualified))
        for k, qualified in coverage_subsets(catalog, logs, overlap_ks, extra).items()
    }


def _score_subsets(
    runs: Sequence[tuple[str, Predictions]],
    truth: GroundTruth,
    reader: AV2Reader,
    settings: EvalSettings,
    subsets: Mapping[str, tuple[str, ...]],
    chosen: Sequence[SampleId],
) -> list[SettingResult]:
    """Every run's metrics on every subset, subset by subset."""
    results = []
    with maps_loaded_once():  # each subset's maps once for all runs
        for subset, members in subsets.items():
            member_set = set(members)
            subset_samples = [s for s in chosen if s[0] in member_set]
            for name, predictions in runs:
                detection = mapping = None
                if subset_samples and predictions.detections is not None and truth.boxes is not None:
                    detection = evaluate_detections(
                        predictions.detections,
                        truth.boxes,
                        settings.detection,
                        reader.split_dir,
                        subset_samples,
                    )
                if subset_samples and predictions.map_elements is not None and truth.map_elements is not None:
                    mapping = evaluate_map(
                        predictions.map_elements, truth.map_elements, settings.mapping, subset_samples
                    )
                results.append(
                    SettingResult(name, subset, len(members), len(subset_samples), detection, mapping)
                )
    return results
