"""Several ablation runs that differ only in their training seed, read side by side: paired differences.

With one seed, the rows of a run start as the same function (the map encoder draws from a stream of its
own, and the fuser's map weights start at zero) and see the same augmentations (the prior's masks draw
from a stream of their own), so a row's difference to the camera-only row of the same seed is the effect
of the prior and of nothing else that the seed decides. Training amplifies any difference, though: paired
rows part within a few steps, so one pair is still one draw. Across seeds, those paired differences show
whether an effect holds. The report of them is `seeds_report`.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap_apps.evaluation.bootstrap import (
    BootstrapSettings,
    MapBootstrap,
    PooledBootstrap,
    pool_trainings,
)
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_map import MapPredictions
from priormap_apps.evaluation.runner import ALL

VARYING = ("seed", "rows")
"""Config keys the runs may differ in; every other key must be equal."""
BASELINE = "no-prior"
FIELDS = ("map_map", "det_map", "cds", "map_without", "det_without")


@dataclass(frozen=True)
class Scores:
    """One row of one run, on all held-out samples (NaN where the run has no such number).

    Attributes:
        map_map: mapping mAP.
        det_map: detection mAP.
        cds: detection composite score.
        map_without: mapping mAP of the same checkpoint with the prior removed at inference.
        det_without: detection mAP likewise.
        map_ap: mapping AP per map class.
        map_ap_without: the same with the prior removed (empty when the row has no such run).
    """

    map_map: float
    det_map: float
    cds: float
    map_without: float = math.nan
    det_without: float = math.nan
    map_ap: dict[str, float] = field(default_factory=dict)
    map_ap_without: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class SeedRun:
    """One ablation run directory: its seed, settings and rows."""

    path: Path
    seed: int
    config: dict[str, Any]
    """The run's settings and the versions of the code that made it."""
    labels: dict[str, str]
    scores: dict[str, Scores]
    samples: tuple[SampleId, ...] = ()
    """The held-out samples the rows were scored on."""


@dataclass(frozen=True)
class SeedSummary:
    """The rows every run has, in the first run's order, and the runs sorted by seed."""

    rows: tuple[str, ...]
    labels: dict[str, str]
    runs: tuple[SeedRun, ...]

    def values(self, row: str, name: str) -> list[float]:
        """Score `name` of `row` per run, in seed order."""
        return [float(getattr(run.scores[row], name)) for run in self.runs]

    def paired(self, row: str, name: str, baseline: str = BASELINE) -> list[float]:
        """Score `name` of `row` minus the baseline row's map mAP (`map_*`) or det mAP (`det_*`), per seed."""
        base = self.values(baseline, "map_map" if name.startswith("map") else "det_map")
        return [a - b for a, b in zip(self.values(row, name), base, strict=True)]


@dataclass(frozen=True)
class Twins:
    """A row's training loss against its camera-only twin's: same seed, same batches, same augmentations.

    Attributes:
        steps: the logged steps both rows have, ascending.
        relative: |loss - twin's loss| / twin's loss at each of them.
    """

    steps: tuple[int, ...]
    relative: tuple[float, ...]

    @property
    def median(self) -> float:
        """The median relative difference over training."""
        return statistics.median(self.relative)

    def to_json(self) -> dict[str, Any]:
        """The steps and differences, for `seeds.json`."""
        return {"steps": list(self.steps), "relative": list(self.relative)}


def _all_subset(results: list[dict[str, Any]]) -> dict[str, Any]:
    entry = next((r for r in results if r["subset"] == ALL), None)
    if entry is None:
        raise FailedPrecondition("results", "a row has no result on the `all` subset")
    return entry


def read_run(path: Path) -> SeedRun:
    """Read `path/results.json` of a finished ablation run.

    Raises:
        NotFound: no results.json there.
        FailedPrecondition: the file is not an ablation's results.
    """
    file = path / "results.json"
    if not file.is_file():
        raise NotFound("run", f"{file} does not exist (not a finished ablation run)")
    data = json.loads(file.read_text())
    if data.get("format") != "priormap-ablation/1":
        found = data.get("format")
        raise FailedPrecondition("run", f"{file} is not an ablation's results (format {found!r})")
    scores, labels = {}, {}
    for row in data["rows"]:
        with_prior = _all_subset(row["results"])
        removed = row.get("results_without_prior")
        without = None if removed is None else _all_subset(removed)
        scores[row["name"]] = Scores(
            map_map=with_prior["mapping"]["mAP"],
            det_map=with_prior["detection"]["mAP"],
            cds=with_prior["detection"]["CDS"],
            map_without=math.nan if without is None else without["mapping"]["mAP"],
            det_without=math.nan if without is None else without["detection"]["mAP"],
            map_ap=dict(with_prior["mapping"]["AP"]),
            map_ap_without={} if without is None else dict(without["mapping"]["AP"]),
        )
        labels[row["name"]] = row["label"]
    # the code versions are compared like settings (absent in runs older than the records)
    settings = {**data["config"], **{k: data.get(k) for k in ("model_version", "builder_version")}}
    samples = tuple((str(s["log_id"]), int(s["timestamp_ns"])) for s in data.get("samples", ()))
    return SeedRun(path, int(data["config"]["seed"]), settings, labels, scores, samples)


def summarise(runs: Sequence[SeedRun]) -> SeedSummary:
    """Check that the runs are one ablation over several seeds, and line them up.

    Raises:
        InvalidArgument: fewer than two runs, a seed twice, or no row that every run has.
        FailedPrecondition: the runs differ in a setting other than the seed and the rows.
    """
    if len(runs) < 2:
        raise InvalidArgument("runs", f"need at least two runs, got {len(runs)}")
    seeds = [r.seed for r in runs]
    if len(set(seeds)) != len(seeds):
        raise InvalidArgument("runs", f"every run needs its own seed, got seeds {seeds}")
    first = runs[0]
    for run in runs[1:]:
        keys = set(first.config) | set(run.config)
        differ = sorted(k for k in keys - set(VARYING) if first.config.get(k) != run.config.get(k))
        if differ:
            raise FailedPrecondition(
                "runs", f"{run.path} and {first.path} differ in more than the seed: {', '.join(differ)}"
            )
    rows = tuple(r for r in first.scores if all(r in run.scores for run in runs))
    if not rows:
        raise InvalidArgument("runs", "the runs have no row in common")
    return SeedSummary(rows, first.labels, tuple(sorted(runs, key=lambda r: r.seed)))


def _losses(path: Path) -> dict[int, float]:
    """Step -> total training loss from a `metrics.csv` (empty when there is none)."""
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f) if r.get("loss")}


def read_twins(summary: SeedSummary, baseline: str = BASELINE) -> dict[str, list[Twins | None]]:
    """Row -> per seed, its training loss against the baseline row's (None where a log is missing).

    Empty when no run has both logs (or there is no baseline row).
    """
    if baseline not in summary.rows:
        return {}
    result: dict[str, list[Twins | None]] = {}
    for row in summary.rows:
        if row == baseline:
            continue
        per_seed: list[Twins | None] = []
        for run in summary.runs:
            a = _losses(run.path / "rows" / row / "train" / "metrics.csv")
            b = _losses(run.path / "rows" / baseline / "train" / "metrics.csv")
            steps = tuple(sorted(step for step in set(a) & set(b) if b[step] != 0))
            relative = tuple(abs(a[step] - b[step]) / abs(b[step]) for step in steps)
            per_seed.append(Twins(steps, relative) if steps else None)
        result[row] = per_seed
    return result if any(t is not None for per in result.values() for t in per) else {}


@dataclass(frozen=True)
class SeedBootstraps:
    """Each seed's paired bootstraps, and their pooled means.

    Attributes:
        paired: row -> per seed, the row against the baseline row of that seed.
        own: row -> per seed, the row with its prior against the same checkpoint without it (the
            prior's own effect); only rows that were scored without their prior in every run.
        paired_mean: row -> the mean of `paired` over the seeds, with its intervals (`pool_trainings`).
        own_mean: likewise for `own`.
    """

    paired: dict[str, list[MapBootstrap]]
    own: dict[str, list[MapBootstrap]]
    paired_mean: dict[str, PooledBootstrap] = field(init=False)
    own_mean: dict[str, PooledBootstrap] = field(init=False)

    def __post_init__(self) -> None:
        # frozen: the means are set once here, from the per-seed bootstraps
        object.__setattr__(self, "paired_mean", {r: pool_trainings(b) for r, b in self.paired.items()})
        object.__setattr__(self, "own_mean", {r: pool_trainings(b) for r, b in self.own.items()})


def bootstrap_seeds(
    summary: SeedSummary, world: Path, settings: BootstrapSettings, baseline: str = BASELINE
) -> SeedBootstraps:
    """The paired block bootstraps of every row: against the baseline row, and against itself unprimed.

    Each run's rows are re-scored from their `rows/<row>/predictions` (and `predictions-without-prior`)
    on the run's held-out samples, with the map ground truth of `world`'s `val` split.

    Raises:
        InvalidArgument: no baseline row in every run, a run without its list of samples, or runs
            scored on other samples (their bootstraps could not be pooled).
        NotFound: a row's predictions are missing, or a sample is not in the world.
    """
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap_apps.evaluation.bootstrap import paired_map_bootstrap
    from priormap_apps.evaluation.groundtruth import read_ground_truth
    from priormap_apps.evaluation.predictions import read_predictions

    if baseline not in summary.rows:
        raise InvalidArgument("runs", f"the bootstrap needs the {baseline} row in every run")
    if any(not run.samples for run in summary.runs):
        raise InvalidArgument("runs", "a run lists no held-out samples (results.json older than the list)")
    if len({frozenset(run.samples) for run in summary.runs}) > 1:
        raise InvalidArgument("runs", "the runs were scored on other held-out samples")
    reader = AV2Reader(
        world, "val", ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=False)
    )
    every = sorted({s for run in summary.runs for s in run.samples})
    truth = read_ground_truth(reader, every, boxes=False, map_elements=True).map_elements or {}

    def map_predictions(run: SeedRun, row: str, name: str = "predictions") -> MapPredictions:
        found = read_predictions(run.path / "rows" / row / name).map_elements
        if found is None:
            raise NotFound(str(run.path / "rows" / row / name), "the row has no map predictions")
        return found

    others = [row for row in summary.rows if row != baseline]
    unprimed = [r for r in others if all(not math.isnan(run.scores[r].map_without) for run in summary.runs)]
    paired: dict[str, list[MapBootstrap]] = {row: [] for row in others}
    own: dict[str, list[MapBootstrap]] = {row: [] for row in unprimed}
    for run in summary.runs:
        reference = map_predictions(run, baseline)  # read once per run, for every row
        for row in others:
            b = map_predictions(run, row)
            paired[row].append(paired_map_bootstrap(reference, b, truth, run.samples, settings=settings))
            if row in own:
                a = map_predictions(run, row, "predictions-without-prior")
                own[row].append(paired_map_bootstrap(a, b, truth, run.samples, settings=settings))
    return SeedBootstraps(paired, own)
