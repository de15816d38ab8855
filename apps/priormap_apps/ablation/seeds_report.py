"""The seeds report: tables, plots and the JSON of several seeded ablation runs read side by side.

`seeds` reads and pairs the runs and bootstraps their differences; this module writes what a reader
looks at (`write_summary`: `seeds.md`, `seeds.json`, `seeds.png`, `paired.png`, `own.png`, `twins.png`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from priormap.errors import InvalidArgument
from priormap_apps.ablation.gate import GAINS, gate_markdown, prior_checks
from priormap_apps.ablation.seeds import (
    BASELINE,
    FIELDS,
    SeedBootstraps,
    SeedSummary,
    Twins,
    bootstrap_seeds,
    read_run,
    read_twins,
    summarise,
)
from priormap_apps.evaluation.bootstrap import BootstrapSettings, MapBootstrap, PooledBootstrap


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
    out = [f"# The ablation over seeds {seeds}", *_means_table(summary)]
    out += _paired_table(summary, baseline)
    if baseline == BASELINE and any(row in summary.rows for row in GAINS):
        out += ["", gate_markdown(prior_checks(summary, boot)).rstrip("\n")]
    out += _class_table(summary)
    if boot:
        out.append(bootstrap_markdown(summary, boot).rstrip("\n"))
    if twins:
        out.append(twins_markdown(summary, twins).rstrip("\n"))
    out += ["", "Runs:", *(f"- seed {r.seed}: `{r.path}`" for r in summary.runs)]
    return "\n".join(out) + "\n"


def _means_table(summary: SeedSummary) -> list[str]:
    """The lines of the table of every row's values per seed and their means."""
    out = [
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
    return out


def _paired_table(summary: SeedSummary, baseline: str) -> list[str]:
    """The lines of the table of differences to the baseline row (none without one)."""
    others = [r for r in summary.rows if r != baseline]
    if baseline not in summary.rows or not others:
        return []
    out = [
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
    return out


def _class_table(summary: SeedSummary) -> list[str]:
    """The lines of the table of map AP per class (none without classes)."""
    classes = list(
        dict.fromkeys(c for run in summary.runs for r in summary.rows for c in run.scores[r].map_ap)
    )
    if not classes:
        return []
    out = [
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
    return out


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
        "prior_checks": [dataclasses.asdict(c) for c in prior_checks(summary, boot)],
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
