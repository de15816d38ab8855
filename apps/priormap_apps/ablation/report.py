"""The ablation's outputs: every row evaluated on the same samples, `results.json`, `results.md` and plots.

Tables follow the paper's layout (rows = settings; detection CDS / mAP / mATE / mASE / mAOE; mapping
AP_ped / AP_div / AP_bound / mAP). Numbers are printed as the evaluator computed them (3 decimals).
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from priormap.data.av2_reader import AV2Reader
from priormap.data.samples import MAP_CLASSES
from priormap_apps.ablation.config import WITHOUT_PRIOR, AblationConfig, RowSpec
from priormap_apps.ablation.stores import store_dir
from priormap_apps.evaluation.coverage import catalog_from_store
from priormap_apps.evaluation.predictions import Predictions, read_predictions
from priormap_apps.evaluation.prior_coverage import COVERAGE_RADIUS_M, coverage_by_log
from priormap_apps.evaluation.report import (
    markdown_table,
    result_to_json,
    row_values,
    style_pr_axes,
    write_report,
)
from priormap_apps.evaluation.runner import ALL, EvalSettings, EvaluationReport, evaluate_runs
from priormap_mapbuilder import BUILDER_VERSION
from priormap_perception import MODEL_VERSION

Say = Callable[[str], None]
CATALOG_STORES = ("semantic", "geometry", "dinov3", "oracle")
"""Whose catalog defines the coverage subsets (the first store the run has)."""


def catalog_store(config: AblationConfig) -> str | None:
    """The store whose catalog gives the overlap-k subsets, or None when no row reads a store."""
    names = [s.name for s in config.store_specs]
    return next((n for n in CATALOG_STORES if n in names), None)


def evaluate_rows(
    config: AblationConfig,
    world: Path,
    out: Path,
    predictions: Mapping[str, Path],
    say: Say,
    stores: Path,
) -> tuple[EvaluationReport, list[tuple[str, Predictions]]]:
    """Evaluate every row on the samples all rows share, overall and on the overlap-k subsets."""
    runs = [(name, read_predictions(path)) for name, path in predictions.items()]
    reader = AV2Reader(world, "val")
    store = catalog_store(config)
    catalog = None if store is None else catalog_from_store(store_dir(stores, store))
    report, truth = evaluate_runs(runs, reader, EvalSettings(overlap_ks=config.overlap_ks), catalog)
    write_report(report, out / "eval", truth, runs, bev_samples=1)
    say(f"evaluate: {len(runs)} rows on {len(report.samples)} samples; subsets {', '.join(report.subsets)}")
    return report, runs


def _provenance(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((path / "provenance.json").read_text())
    return data


def _settings(config: AblationConfig) -> str:
    """` with a=1, b=2` for the model settings of every row, or nothing."""
    if not config.model_settings:
        return ""
    return " with " + ", ".join(f"`{s}`" for s in config.model_settings)


def _cells(values: list[float], signed: tuple[int, ...] = ()) -> list[str]:
    """3-decimal cells, `n/a` for NaN, with a sign at the `signed` positions."""
    return [
        "n/a" if math.isnan(v) else (f"{v:+.3f}" if i in signed else f"{v:.3f}") for i, v in enumerate(values)
    ]


def results_markdown(
    config: AblationConfig,
    report: EvaluationReport,
    rows: tuple[RowSpec, ...],
    wall_s: float,
    coverage: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """`results.md`: the main table, Δ against the camera-only row, the coverage subsets, notes.

    `coverage`: row label -> log -> mean share of the true map vertices its prior covers.
    """
    main = [(r.label, report.result(r.name, ALL)) for r in rows]
    out = [
        f"# Ablation ({config.preset})",
        "",
        f"{len(report.samples)} held-out samples of {len(report.subsets[ALL])} val logs; every row trains "
        f"`{config.model}`{_settings(config)} for {config.steps} steps (batch {config.batch_size}, "
        f"seed {config.seed}). "
        "Detection: AV2 evaluator, 50 m. Mapping: x ±30 m, y ±15 m, Chamfer 0.5/1.0/1.5 m.",
        "",
        markdown_table(main),
    ]
    base = next((r for r in rows if r.store is None), None)
    if base is not None and len(rows) > 1:
        ref = row_values(report.result(base.name, ALL))
        headers = ["Setting", "ΔCDS", "ΔmAP (det)", "ΔmAP (map)"]
        lines = ["| " + " | ".join(headers) + " |", "|:---|---:|---:|---:|"]
        for r in rows:
            if r is base:
                continue
            values = row_values(report.result(r.name, ALL))
            cells = [values[0] - ref[0], values[1] - ref[1], values[8] - ref[8]]
            lines.append(
                "| " + " | ".join([r.label, *("n/a" if math.isnan(c) else f"{c:+.3f}" for c in cells)]) + " |"
            )
        out += ["", f"Differences to the {base.label} row:", "", *lines]
    removed = [r for r in rows if r.name + WITHOUT_PRIOR in report.runs]
    if removed:
        headers = ["Setting", "map mAP", "without", "Δ", "det mAP", "without", "Δ"]
        lines = ["| " + " | ".join(headers) + " |", "|:---|" + "---:|" * 6]
        for r in removed:
            with_prior = row_values(report.result(r.name, ALL))
            without = row_values(report.result(r.name + WITHOUT_PRIOR, ALL))
            cells = []
            for i in (8, 1):  # map mAP, det mAP
                cells += [with_prior[i], without[i], without[i] - with_prior[i]]
            lines.append("| " + " | ".join([r.label, *_cells(cells, signed=(2, 5))]) + " |")
        out += [
            "",
            "The prior removed at inference (the same checkpoints, an empty patch): what each row takes "
            "from its prior.",
            "",
            *lines,
        ]
    if coverage:
        out += ["", *_coverage_lines(coverage)]
    if len(report.subsets) > 1:
        subset_rows = [
            (f"{subset}: {r.label}", report.result(r.name, subset)) for subset in report.subsets for r in rows
        ]
        out += ["", "## Coverage subsets", "", markdown_table(subset_rows, counts=True)]
    if report.notes:
        out += ["", "Notes:", *(f"- {n}" for n in report.notes)]
    out += ["", f"Wall time of this invocation: {wall_s:.0f} s."]
    return "\n".join(out) + "\n"


def _coverage_lines(coverage: Mapping[str, Mapping[str, float]]) -> list[str]:
    """The prior-coverage table: per row, the mean and the lowest log's share of covered map vertices."""
    lines = [
        "Prior coverage: the share of the true map vertices with a prior point within "
        f"{COVERAGE_RADIUS_M:g} m (a log its prior does not cover cannot show what the prior does).",
        "",
        "| Setting | mean | lowest log | logs below 50 % |",
        "|:---|---:|---:|---:|",
    ]
    for label, by_log in coverage.items():
        worst = min(by_log, key=lambda log: by_log[log])
        low = sum(v < 0.5 for v in by_log.values())
        mean = statistics.fmean(by_log.values())
        lines.append(f"| {label} | {mean:.1%} | {by_log[worst]:.1%} ({worst[:8]}) | {low} of {len(by_log)} |")
    return lines


def plot_bars(report: EvaluationReport, rows: tuple[RowSpec, ...], path: Path) -> Path:
    """Grouped bars per row: detection CDS, detection mAP, map mAP (all held-out samples)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    metrics = (("CDS", 0), ("det mAP", 1), ("map mAP", 8))
    values = np.array([[row_values(report.result(r.name, ALL))[i] for _, i in metrics] for r in rows])
    x = np.arange(len(rows))
    width = 0.8 / len(metrics)
    fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 3, 4))
    for j, (name, _) in enumerate(metrics):
        bars = ax.bar(x + (j - 1) * width, np.nan_to_num(values[:, j]), width, label=name)
        ax.bar_label(bars, labels=[f"{v:.3f}" for v in values[:, j]], fontsize=7, padding=1)
    ax.set_xticks(x, [r.name for r in rows])
    ax.set_ylabel("score")
    ax.set_title(f"Ablation on {len(report.samples)} held-out samples")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_map_pr(
    report: EvaluationReport, rows: tuple[RowSpec, ...], path: Path, threshold_m: float = 1.0
) -> Path:
    """Map PR curves at one Chamfer threshold: one panel per class, one line per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(MAP_CLASSES), figsize=(5 * len(MAP_CLASSES), 4), squeeze=False)
    for ax, name in zip(axes[0], MAP_CLASSES, strict=True):
        for r in rows:
            mapping = report.result(r.name, ALL).mapping
            curve = None if mapping is None else mapping.pr_curves.get((name, threshold_m))
            if curve is not None and len(curve.recall):
                assert mapping is not None
                ax.plot(
                    curve.recall, curve.precision, label=f"{r.name} (AP {mapping.ap.get(name, math.nan):.3f})"
                )
        ax.set_title(f"{name} @ {threshold_m:g} m")
        style_pr_axes(ax, legend_loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def plot_training(out: Path, rows: tuple[RowSpec, ...], path: Path) -> Path:
    """Training curves of every row from its `metrics.csv` (trailing mean over 1/12 of the points)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("loss", "total loss"), ("det_box", "detection box L1"), ("map_line", "map polyline L1"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for r in rows:
        path_csv = out / "rows" / r.name / "train" / "metrics.csv"
        if not path_csv.is_file():
            continue
        with path_csv.open(newline="") as f:
            table = list(csv.DictReader(f))
        steps = [int(row["step"]) for row in table]
        for ax, (column, _) in zip(axes[0], panels, strict=True):
            values = [float(row[column]) for row in table if row.get(column)]
            window = max(1, len(values) // 12)  # trailing mean: batch-2 losses are noisy
            smooth = [statistics.fmean(values[max(0, i - window + 1) : i + 1]) for i in range(len(values))]
            if smooth:
                ax.plot(steps[: len(smooth)], smooth, label=r.name, linewidth=1)
    for ax, (_, title) in zip(axes[0], panels, strict=True):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def write_results(
    config: AblationConfig,
    out: Path,
    evaluated: tuple[EvaluationReport, list[tuple[str, Predictions]]],
    predictions: Mapping[str, Path],
    timings: Mapping[str, float],
    wall_s: float,
    say: Say,
) -> dict[str, Any]:
    """Write `results.json`, `results.md`, `bars.png`, `pr_map.png`, `training.png`; returns the results."""
    report, _ = evaluated
    rows = config.row_specs
    row_objects = []
    for r in rows:
        provenance = _provenance(predictions[r.name])
        counts = [s.get("prior_points", 0) for s in provenance["samples"]]
        row_objects.append(
            {
                "name": r.name,
                "label": r.label,
                "variant": r.variant,
                "store": r.store,
                "largest_k": r.largest_k,
                "prior": report.runs[r.name].prior,
                "map_bev_channels": provenance["map_bev_channels"],
                "mean_prior_points": statistics.fmean(counts) if counts else 0.0,
                "map_coverage_by_log": coverage_by_log(provenance["samples"]) if r.store else None,
                "prior_sources": {
                    f"{s['log_id']}@{s['timestamp_ns']}": s.get("traversals", [])
                    for s in provenance["samples"]
                },
                "results": [result_to_json(report.result(r.name, subset)) for subset in report.subsets],
                "results_without_prior": (
                    [result_to_json(report.result(r.name + WITHOUT_PRIOR, s)) for s in report.subsets]
                    if r.name + WITHOUT_PRIOR in report.runs
                    else None
                ),
            }
        )
    results: dict[str, Any] = {
        "format": "priormap-ablation/1",
        "config": config.to_json(),
        "model_version": MODEL_VERSION,
        "builder_version": BUILDER_VERSION if config.store_specs else None,
        "catalog_store": catalog_store(config),
        "samples": [{"log_id": log, "timestamp_ns": ts} for log, ts in report.samples],
        "subsets": {name: list(logs) for name, logs in report.subsets.items()},
        "rows": row_objects,
        "timings_s": dict(timings),
        "wall_s": wall_s,
        "notes": list(report.notes),
    }
    (out / "results.json").write_text(json.dumps(results, indent=1, allow_nan=False))
    coverage = {o["label"]: o["map_coverage_by_log"] for o in row_objects if o["map_coverage_by_log"]}
    (out / "results.md").write_text(results_markdown(config, report, rows, wall_s, coverage))
    plot_bars(report, rows, out / "bars.png")
    plot_map_pr(report, rows, out / "pr_map.png")
    plot_training(out, rows, out / "training.png")
    say(f"report: {out / 'results.json'}, {out / 'results.md'}, bars.png, pr_map.png, training.png, eval/")
    return results
