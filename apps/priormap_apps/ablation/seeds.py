"""Several ablation runs that differ only in their training seed, read side by side: paired differences.

With one seed, the rows of a run start as the same function (the map encoder draws from a stream of its
own, and the fuser's map weights start at zero) and see the same augmentations (the prior's masks draw
from a stream of their own), so a row's difference to the camera-only row of the same seed is the effect
of the prior and of nothing else that the seed decides. Training amplifies any difference, though: paired
rows part within a few steps, so one pair is still one draw. Across seeds, those paired differences show
whether an effect holds.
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
from priormap_apps.evaluation.predictions import MapPredictions, SampleId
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


def twins_markdown(summary: SeedSummary, twins: dict[str, list[Twins | None]]) -> str:
    """Per row and seed: the relative loss difference to the twin at the first logged step, and its median."""
    if not twins:
        return ""
    out = [
        "",
        "Paired rows in training: each row's total training loss against its camera-only twin's (same seed, "
        "same batches), as |L - L0| / L0. Rows paired exactly start equal (0 at step 1); training then "
        "amplifies the prior's first effect.",
        "",
        "| Setting | seed | first logged step | difference there | median over training |",
        "|:---|---:|---:|---:|---:|",
    ]
    for row, per_seed in twins.items():
        for run, twin in zip(summary.runs, per_seed, strict=True):
            if twin is None:
                continue
            cells = [summary.labels[row], str(run.seed), str(twin.steps[0])]
            cells += [f"{twin.relative[0]:.2e}", f"{twin.median:.2e}"]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def plot_twins(summary: SeedSummary, twins: dict[str, list[Twins | None]], path: Path) -> Path:
    """Relative loss difference to the camera-only twin over training: a panel per row, a line per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-7  # a log axis has no zero: exact agreement is drawn on this line
    fig, axes = plt.subplots(1, len(twins), figsize=(4.6 * len(twins), 3.4), squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, (row, per_seed) in zip(axes[0], twins.items(), strict=True):
        for i, (run, twin) in enumerate(zip(summary.runs, per_seed, strict=True)):
            if twin is not None:
                ys = [max(v, floor) for v in twin.relative]
                ax.plot(twin.steps, ys, color=colours(i % 10), lw=1, label=f"seed {run.seed}")
        ax.set_yscale("log")
        ax.set_title(f"{summary.labels[row]} against camera-only", fontsize=8)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel(f"|L - L0| / L0 (floor {floor:g})")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _json(value: float) -> float | None:
    return None if math.isnan(value) else value


def _mean(values: list[float]) -> float:
    """The mean, or NaN when a value is missing (NaN) or there is none."""
    return math.nan if not values or any(math.isnan(v) for v in values) else statistics.fmean(values)


def _fmt(value: float, signed: bool = False) -> str:
    if math.isnan(value):
        return "—"
    return f"{value:+.3f}" if signed else f"{value:.3f}"


def _per_seed(values: list[float], signed: bool = False) -> str:
    return " / ".join(_fmt(v, signed) for v in values)


def summary_markdown(
    summary: SeedSummary,
    baseline: str = BASELINE,
    boot: SeedBootstraps | None = None,
    twins: dict[str, list[Twins | None]] | None = None,
) -> str:
    """Per row: map and detection mAP per seed and their mean; with a baseline row, the paired differences.

    With `boot`, the paired differences' sampling intervals follow (`bootstrap_markdown`); with `twins`,
    how far the paired rows trained apart (`twins_markdown`).
    """
    seeds = ", ".join(str(r.seed) for r in summary.runs)
    out = [
        f"# The ablation over seeds {seeds}",
        "",
        "All held-out samples. Per-seed values in seed order, then their mean (sample standard "
        "deviation in brackets). *Without* is the same checkpoint with its prior removed at inference.",
        "",
        "| Setting | map mAP | mean | without | mean | det mAP | mean |",
        "|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in summary.rows:
        maps, dets = summary.values(row, "map_map"), summary.values(row, "det_map")
        without = summary.values(row, "map_without")
        spread = f" ({statistics.stdev(maps):.3f})" if len(maps) > 1 else ""
        cells = [
            summary.labels[row],
            _per_seed(maps),
            _fmt(_mean(maps)) + spread,
            _per_seed(without),
            _fmt(_mean(without)),
            _per_seed(dets),
            _fmt(_mean(dets)),
        ]
        out.append("| " + " | ".join(cells) + " |")
    others = [r for r in summary.rows if r != baseline]
    if baseline in summary.rows and others:
        out += [
            "",
            f"Paired differences to the {summary.labels[baseline]} row of the same seed (positive: better "
            "than the camera-only row); *seeds ahead* counts the seeds with a positive difference.",
            "",
            "| Setting | Δ map mAP | mean | seeds ahead | Δ without the prior | mean | Δ det mAP | mean |",
            "|:---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for row in others:
            dmap = summary.paired(row, "map_map", baseline)
            dwithout = summary.paired(row, "map_without", baseline)
            ddet = summary.paired(row, "det_map", baseline)
            ahead = f"{sum(d > 0 for d in dmap)} of {len(dmap)}"
            cells = [
                summary.labels[row],
                _per_seed(dmap, True),
                _fmt(_mean(dmap), True),
                ahead,
                _per_seed(dwithout, True),
                _fmt(_mean(dwithout), True),
                _per_seed(ddet, True),
                _fmt(_mean(ddet), True),
            ]
            out.append("| " + " | ".join(cells) + " |")
    classes = list(
        dict.fromkeys(c for run in summary.runs for r in summary.rows for c in run.scores[r].map_ap)
    )
    if classes:
        out += [
            "",
            "Map AP per class, mean over the seeds (with the prior removed after the slash):",
            "",
            "| Setting | " + " | ".join(f"AP {c}" for c in classes) + " |",
            "|:---|" + "---:|" * len(classes),
        ]
        for row in summary.rows:
            cells = []
            for c in classes:
                cell = _fmt(_mean([run.scores[row].map_ap.get(c, math.nan) for run in summary.runs]))
                removed = [run.scores[row].map_ap_without.get(c, math.nan) for run in summary.runs]
                if not math.isnan(_mean(removed)):
                    cell += " / " + _fmt(_mean(removed))
                cells.append(cell)
            out.append("| " + " | ".join([summary.labels[row], *cells]) + " |")
    if boot:
        out.append(bootstrap_markdown(summary, boot).rstrip("\n"))
    if twins:
        out.append(twins_markdown(summary, twins).rstrip("\n"))
    out += ["", "Runs:", *(f"- seed {r.seed}: `{r.path}`" for r in summary.runs)]
    return "\n".join(out) + "\n"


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


def _pooled_cell(pooled: PooledBootstrap) -> str:
    s, t = pooled.sampling, pooled.total
    return f"{pooled.mean:+.3f} [{s.low:+.3f}, {s.high:+.3f}] [{t.low:+.3f}, {t.high:+.3f}]"


def bootstrap_markdown(summary: SeedSummary, boot: SeedBootstraps) -> str:
    """The paired differences per seed with their sampling intervals, and their means over the seeds."""
    if not boot.paired:
        return ""
    first = next(iter(boot.paired.values()))[0]
    settings = first.settings
    seeds = [f"seed {run.seed}" for run in summary.runs]
    header = (
        "| Setting | "
        + " | ".join(seeds)
        + " | intervals above zero | mean [samples] [samples and trainings] |"
    )
    rule = "|:---|" + "---:|" * (len(seeds) + 2)
    out = [
        "",
        f"Sampling intervals: each seed's paired Δ map mAP with its {100 * settings.level:g} % interval "
        f"over the held-out samples (paired block bootstrap, {settings.resamples} resamples of "
        f"{first.num_blocks} blocks of up to {settings.block} consecutive samples of one log). An interval "
        "is what the samples alone could change; the spread between seeds is what another training changes. "
        "The mean over the seeds has two intervals: the samples redrawn (the same resample for every seed), "
        "and the samples and the seeds redrawn (seeds with replacement), which holds both sources of noise "
        "and with few seeds errs narrow.",
        "",
        header,
        rule,
    ]
    tables = [("paired", boot.paired, boot.paired_mean)]
    if boot.own:
        tables.append(("own", boot.own, boot.own_mean))
    for which, found, pooled in tables:
        if which == "own":
            out += [
                "",
                "The prior's own effect: each row with its prior against the same checkpoint with the prior "
                "removed at inference (Δ = with - without), same intervals.",
                "",
                header,
                rule,
            ]
        for row, per_seed in found.items():
            cells = [f"{b.delta.value:+.3f} [{b.delta.low:+.3f}, {b.delta.high:+.3f}]" for b in per_seed]
            above = f"{sum(b.delta.low > 0 for b in per_seed)} of {len(per_seed)}"
            out.append(
                "| " + " | ".join([summary.labels[row], *cells, above, _pooled_cell(pooled[row])]) + " |"
            )
    return "\n".join(out) + "\n"


def plot_paired(
    summary: SeedSummary,
    boot: dict[str, list[MapBootstrap]],
    path: Path,
    ylabel: str = "Δ map mAP (row - camera-only)",
) -> Path:
    """Paired Δ map mAP per seed with its sampling interval, one colour per row, the mean as a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2.4 + 0.9 * len(summary.runs) * max(1, len(boot)), 3.4))
    colours = plt.get_cmap("tab10")
    width = 0.8 / max(1, len(boot))
    for k, (row, per_seed) in enumerate(boot.items()):
        xs = [i + (k - (len(boot) - 1) / 2) * width for i in range(len(per_seed))]
        ys = [b.delta.value for b in per_seed]
        errors = [
            [b.delta.value - b.delta.low for b in per_seed],
            [b.delta.high - b.delta.value for b in per_seed],
        ]
        ax.errorbar(xs, ys, yerr=errors, fmt="o", color=colours(k % 10), capsize=3, label=summary.labels[row])
        mean = statistics.fmean(ys)
        ax.hlines(mean, xs[0] - width / 2, xs[-1] + width / 2, color=colours(k % 10), lw=1, ls="--")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(range(len(summary.runs)), [f"seed {run.seed}" for run in summary.runs])
    ax.set_ylabel(ylabel)
    ax.set_title("paired Δ per seed, sampling interval; dashed: mean over seeds", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def plot_seeds(summary: SeedSummary, path: Path) -> Path:
    """Map and detection mAP per row: one line per seed through its rows, hollow markers without the prior."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(4.0 + 1.6 * len(summary.rows), 3.6))
    x = list(range(len(summary.rows)))
    colours = plt.get_cmap("tab10")
    panels = (("map_map", "map_without", "map mAP"), ("det_map", "det_without", "detection mAP"))
    for ax, (name, without, title) in zip(axes, panels, strict=True):
        for i, run in enumerate(summary.runs):
            colour = colours(i % 10)
            ys = [getattr(run.scores[r], name) for r in summary.rows]
            ax.plot(x, ys, "-o", color=colour, lw=1, ms=5, label=f"seed {run.seed}")
            hollow = [getattr(run.scores[r], without) for r in summary.rows]
            ax.plot([v + 0.12 for v in x], hollow, "o", mfc="none", color=colour, ms=5)
        means = [_mean(summary.values(r, name)) for r in summary.rows]
        ax.plot(x, means, "_", color="black", ms=22, mew=2, label="mean")
        ax.set_xticks(x, [summary.labels[r] for r in summary.rows], rotation=20, ha="right", fontsize=7)
        ax.set_title(f"{title} (hollow: prior removed)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _bootstrap_json(boot: SeedBootstraps, row: str) -> dict[str, Any]:
    """A row's bootstraps for `seeds.json` (nothing for the baseline row)."""
    out: dict[str, Any] = {}
    for key, found, pooled in (
        ("bootstrap", boot.paired, boot.paired_mean),
        ("own_bootstrap", boot.own, boot.own_mean),
    ):
        if row in found:
            out[key] = [b.to_json() for b in found[row]]
            out[f"{key}_mean"] = pooled[row].to_json()
    return out


def write_summary(
    run_dirs: Sequence[Path],
    out: Path,
    baseline: str = BASELINE,
    world: Path | None = None,
    bootstrap: BootstrapSettings | None = None,
) -> SeedSummary:
    """Read the runs, write `out/seeds.md`, `out/seeds.json` and `out/seeds.png`; returns the summary.

    With `bootstrap` (and the runs' `world`), each seed's paired map-mAP differences, and each prior
    row's own effect, also get their sampling intervals, and their means over the seeds two intervals
    (`bootstrap_seeds`), in the tables and in `out/paired.png` and `out/own.png`. Where the runs keep
    their training logs, how far each row trained from its camera-only twin goes to `out/twins.png`.
    """
    summary = summarise([read_run(p) for p in run_dirs])
    boot = None
    if bootstrap is not None:
        if world is None:
            raise InvalidArgument("world", "the bootstrap re-scores the rows: it needs the runs' world")
        boot = bootstrap_seeds(summary, world, bootstrap, baseline)
    twins = read_twins(summary, baseline)
    out.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": "priormap-ablation-seeds/1",
        "seeds": [r.seed for r in summary.runs],
        "runs": [str(r.path) for r in summary.runs],
        "rows": {
            row: {
                "label": summary.labels[row],
                **{f: [_json(v) for v in summary.values(row, f)] for f in FIELDS},
                "map_ap": [run.scores[row].map_ap for run in summary.runs],
                "map_ap_without": [run.scores[row].map_ap_without or None for run in summary.runs],
                **(_bootstrap_json(boot, row) if boot is not None else {}),
                **(
                    {"twins": [None if t is None else t.to_json() for t in twins[row]]}
                    if row in twins
                    else {}
                ),
            }
            for row in summary.rows
        },
    }
    (out / "seeds.json").write_text(json.dumps(payload, indent=1, allow_nan=False))
    (out / "seeds.md").write_text(summary_markdown(summary, baseline, boot, twins))
    plot_seeds(summary, out / "seeds.png")
    if boot is not None and boot.paired:
        plot_paired(summary, boot.paired, out / "paired.png")
    if boot is not None and boot.own:
        plot_paired(summary, boot.own, out / "own.png", "Δ map mAP (with prior - without)")
    if twins:
        plot_twins(summary, twins, out / "twins.png")
    return summary
