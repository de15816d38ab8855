"""Reports of an evaluation: JSON, markdown tables laid out like the paper's, PR-curve and BEV PNGs.

Table layout (the vision-prior paper's Table I): one row per setting (run, or run on a coverage
subset), columns CDS, mAP, mATE, mASE, mAOE (AV2 detection, 50 m) then AP_ped, AP_div, AP_bound, mAP
(vectorised map, 60 x 30 m, Chamfer 0.5/1.0/1.5 m). With two runs, a row of differences follows.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data.samples import MAP_CLASSES
from priormap.geometry import yaw_from_quaternions
from priormap_apps.evaluation.groundtruth import GroundTruth
from priormap_apps.evaluation.predictions import Predictions
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.runner import ALL, EvaluationReport, SettingResult

DETECTION_HEADERS = ("CDS", "mAP", "mATE", "mASE", "mAOE")
MAP_HEADERS = ("AP_ped", "AP_div", "AP_bound", "mAP")
MISSING = "n/a"
CLASS_COLOURS = {"ped_crossing": "tab:blue", "divider": "tab:orange", "boundary": "tab:green"}


# ------------------------------------------------------------------------------------------ JSON


def result_to_json(result: SettingResult) -> dict[str, Any]:
    """One (run, subset) result."""
    return {
        "run": result.run,
        "subset": result.subset,
        "num_logs": result.num_logs,
        "num_samples": result.num_samples,
        "detection": result.detection.to_json() if result.detection else None,
        "mapping": result.mapping.to_json() if result.mapping else None,
    }


def report_to_json(report: EvaluationReport) -> dict[str, Any]:
    """The whole report (no PR curves, no per-sample data)."""
    return {
        "format": "priormap-eval/1",
        "runs": {name: meta.to_json() | {"samples": None} for name, meta in report.runs.items()},
        "num_samples": len(report.samples),
        "subsets": {name: list(logs) for name, logs in report.subsets.items()},
        "results": [result_to_json(r) for r in report.results],
        "notes": list(report.notes),
    }


# ------------------------------------------------------------------------------------------ markdown


def row_values(result: SettingResult) -> list[float]:
    """The 9 table values of a result (NaN where not evaluated)."""
    nan = float("nan")
    det = result.detection
    values = [det.cds, det.map, det.mate, det.mase, det.maoe] if det else [nan] * 5
    mapping = result.mapping
    if mapping:
        values += [mapping.ap[c] if c in mapping.averaged_classes else nan for c in MAP_CLASSES]
        values.append(mapping.map)
    else:
        values += [nan] * 4
    return values


def _cell(value: float, signed: bool = False) -> str:
    if math.isnan(value):
        return MISSING
    return f"{value:+.3f}" if signed else f"{value:.3f}"


def markdown_table(
    rows: Sequence[tuple[str, SettingResult]], delta: bool = False, counts: bool = False
) -> str:
    """A markdown table with one row per (label, result).

    Args:
        rows: (row label, result) pairs.
        delta: append a row "Δ" = last row minus first row.
        counts: add #logs and #samples columns.
    """
    headers = ["Setting", *DETECTION_HEADERS, *MAP_HEADERS] + (["#logs", "#samples"] if counts else [])
    lines = [
        "| " + " | ".join(headers) + " |",
        "|" + "|".join([":---"] + ["---:"] * (len(headers) - 1)) + "|",
    ]
    for label, result in rows:
        cells = [label, *(_cell(v) for v in row_values(result))]
        if counts:
            cells += [str(result.num_logs), str(result.num_samples)]
        lines.append("| " + " | ".join(cells) + " |")
    if delta and len(rows) >= 2:
        first, last = row_values(rows[0][1]), row_values(rows[-1][1])
        cells = ["Δ", *(_cell(b - a, signed=True) for a, b in zip(first, last, strict=True))]
        if counts:
            cells += ["", ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _run_label(report: EvaluationReport, run: str) -> str:
    meta = report.runs[run]
    return f"{run} ({meta.model}; prior: {meta.prior})"


def report_markdown(report: EvaluationReport) -> str:
    """The report as markdown: the main table, the coverage-subset table, per-class AP, notes."""
    runs = list(report.runs)
    # The run without a prior first, so that Δ reads "with prior minus without".
    runs.sort(key=lambda r: report.runs[r].prior != "none")
    out = [
        f"## Evaluation on {len(report.samples)} samples of {len(report.subsets[ALL])} logs",
        "",
        "Detection: AV2, official evaluator, 50 m (columns CDS … mAOE; averages over the classes with ground "
        "truth). Mapping: StreamMapNet/MapTracker protocol, x ±30 m, y ±15 m, Chamfer 0.5/1.0/1.5 m "
        "(columns AP_ped … mAP).",
        "",
        markdown_table([(_run_label(report, r), report.result(r, ALL)) for r in runs], delta=len(runs) > 1),
    ]
    if len(report.subsets) > 1:
        rows = []
        for subset in report.subsets:
            for r in runs:
                prior = "w/o prior" if report.runs[r].prior == "none" else "w/ prior"
                rows.append((f"{subset}: {r} ({prior})", report.result(r, subset)))
        out += ["", "### Coverage subsets", "", markdown_table(rows, counts=True)]
    detection_classes: list[str] = []
    for r in runs:
        det = report.result(r, ALL).detection
        if det:
            detection_classes += [c for c in det.averaged_categories if c not in detection_classes]
    if detection_classes:
        # ATE and AOE per class: a class without a true positive enters the means at 2 m and pi rad.
        lines = [
            "| Class | " + " | ".join(f"{r} AP | {r} CDS | {r} ATE | {r} AOE" for r in runs) + " | #GT |"
        ]
        lines.append("|" + "|".join([":---"] + ["---:"] * (4 * len(runs) + 1)) + "|")
        for c in detection_classes:
            cells = [c]
            num_gt = 0
            for r in runs:
                det = report.result(r, ALL).detection
                per = det.per_class.get(c) if det else None
                cells += [_cell(x) for x in (per.ap, per.cds, per.ate, per.aoe)] if per else [MISSING] * 4
                num_gt = max(num_gt, per.num_gt if per else 0)
            lines.append("| " + " | ".join([*cells, str(num_gt)]) + " |")
        out += ["", "### Detection per class", "", *lines]
    pooled = [(r, det.pooled) for r in runs if (det := report.result(r, ALL).detection) and det.pooled]
    if pooled:
        lines = [
            "| Run | threshold | TP | recall | near, same class | near, any class | precision "
            "| median score TP | median score FP | P(TP > FP) |",
            "|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r, p in pooled:
            for i, t in enumerate(p.thresholds_m):
                cells = [r, f"{t:g} m", str(p.true_positives[i]), _cell(p.recall[i])]
                cells += [_cell(v[i]) if v else MISSING for v in (p.near_same_class, p.near_any_class)]
                cells += [_cell(v[i]) for v in (p.precision, p.median_score_tp, p.median_score_fp)]
                cells.append(_cell(p.separation[i]))
                lines.append("| " + " | ".join(cells) + " |")
        out += [
            "",
            "### Detection, all classes pooled",
            "",
            "av2's class-aware assignment of the evaluated detections, per threshold. Recall says how many "
            "objects have a box close enough; P(TP > FP) says whether the scores rank those boxes above the "
            "rest (0.5: not at all). The near columns bound recall from above: objects with any box of "
            "their class within the threshold, assigned or not, and with any box at all.",
            "",
            *lines,
        ]
    if report.notes:
        out += ["", "Notes:", *(f"- {n}" for n in report.notes)]
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------ figures


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def plot_pr_curves(result: SettingResult, path: Path) -> Path | None:
    """PR curves of one result: detection per class at 2 m, map per class at each threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = int(result.detection is not None) + int(result.mapping is not None)
    if panels == 0:
        return None
    fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 5), squeeze=False)
    column = 0
    if result.detection is not None:
        ax = axes[0, column]
        for category, curve in sorted(result.detection.pr_curves.items()):
            if len(curve.recall):
                ax.plot(
                    curve.recall,
                    curve.precision,
                    label=f"{category} ({result.detection.per_class[category].ap:.2f})",
                )
        ax.set_title(
            f"Detection PR at {result.detection.config.tp_threshold_m:g} m ({result.run}, {result.subset})"
        )
        column += 1
    if result.mapping is not None:
        ax = axes[0, column]
        styles = ("-", "--", ":")
        for (name, threshold), curve in sorted(result.mapping.pr_curves.items()):
            if len(curve.recall):
                style = styles[result.mapping.config.thresholds_m.index(threshold) % len(styles)]
                ax.plot(
                    curve.recall,
                    curve.precision,
                    style,
                    color=CLASS_COLOURS[name],
                    label=f"{name} @ {threshold:g} m",
                )
        ax.set_title(f"Map PR, Chamfer ({result.run}, {result.subset})")
    for ax in axes[0]:
        style_pr_axes(ax, legend_loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def style_pr_axes(ax: Any, legend_loc: str) -> None:
    """The shared look of a precision-recall panel: unit square, labels, grid, legend (when it has curves)."""
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc=legend_loc)
    else:
        ax.text(0.5, 0.5, "no curve to show", ha="center", va="center", transform=ax.transAxes, alpha=0.6)


def _footprints(frame: Any) -> np.ndarray[Any, Any]:
    """(M, 5, 2) closed BEV rectangles of a box table (tx, ty, length, width, quaternion yaw)."""
    yaw = yaw_from_quaternions(frame[["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64))
    half = np.stack([frame["length_m"].to_numpy() / 2, frame["width_m"].to_numpy() / 2], axis=-1)  # (M, 2)
    unit = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=np.float64)  # (5, 2)
    local = unit[None] * half[:, None]  # (M, 5, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1] + frame["tx_m"].to_numpy()[:, None]
    y = s * local[..., 0] + c * local[..., 1] + frame["ty_m"].to_numpy()[:, None]
    return np.stack([x, y], axis=-1)


def plot_bev(
    sample: SampleId, truth: GroundTruth, predictions: Predictions, path: Path, min_score: float = 0.3
) -> Path:
    """A bird's-eye view of one sample: ground truth (black/solid) and predictions (red/dashed).

    Boxes within 50 m and map elements of the 60 x 30 m region are drawn in the ego frame (x forward up
    the page); predictions below `min_score` are left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log_id, timestamp_ns = sample
    fig, ax = plt.subplots(figsize=(7, 9))
    if truth.boxes is not None:
        gt = truth.boxes
        gt = gt.loc[(gt["log_id"] == log_id) & (gt["timestamp_ns"] == timestamp_ns)]
        for poly in _footprints(gt):
            ax.plot(-poly[:, 1], poly[:, 0], color="black", lw=0.8)
    if predictions.detections is not None:
        dt = predictions.detections
        dt = dt.loc[
            (dt["log_id"] == log_id) & (dt["timestamp_ns"] == timestamp_ns) & (dt["score"] >= min_score)
        ]
        for poly in _footprints(dt):
            ax.plot(-poly[:, 1], poly[:, 0], color="red", lw=0.8, ls="--")
    if truth.map_elements is not None and sample in truth.map_elements:
        elements = truth.map_elements[sample]
        for points, label in zip(elements.points_m, elements.labels, strict=True):
            ax.plot(
                -points[:, 1], points[:, 0], color=CLASS_COLOURS[MAP_CLASSES[int(label)]], lw=2.0, alpha=0.5
            )
    if predictions.map_elements is not None:
        rows = predictions.map_elements.group_by_sample().get(sample, np.zeros(0, dtype=np.int64))
        for i in rows:
            if predictions.map_elements.score[i] < min_score:
                continue
            points = predictions.map_elements.points_m[i]
            colour = CLASS_COLOURS[MAP_CLASSES[int(predictions.map_elements.label[i])]]
            ax.plot(-points[:, 1], points[:, 0], color=colour, lw=1.0, ls="--")
    ax.plot([-15, 15, 15, -15, -15], [-30, -30, 30, 30, -30], color="grey", lw=0.6, ls=":")
    circle = np.linspace(0, 2 * np.pi, 200)
    ax.plot(50 * np.cos(circle), 50 * np.sin(circle), color="grey", lw=0.4, ls=":")
    ax.plot([0], [0], marker="^", color="black")
    ax.set_aspect("equal")
    ax.set_xlim(-52, 52)
    ax.set_ylim(-52, 52)
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(
        f"{log_id[:8]} @ {timestamp_ns}\nGT solid, {predictions.meta.model} dashed (score ≥ {min_score:g})",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_prior_patch(
    xyz_ego: np.ndarray[Any, Any],
    rgb: np.ndarray[Any, Any] | None,
    sample: SampleId,
    truth: GroundTruth | None,
    path: Path,
    title: str = "",
    colour: str = "height",
) -> Path:
    """A bird's-eye view of a prior patch as the model receives it, with the sample's map ground truth.

    Points are drawn in the ego frame as `plot_bev` draws (x forward up the page), lowest first, coloured
    by height (`colour="height"`, the default: dark camera colours vanish on a page) or in their own colour
    (`colour="rgb"`, grey without RGB); the map elements of the 60 x 30 m region are drawn over them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    inside = (np.abs(xyz_ego[:, 0]) <= 52) & (np.abs(xyz_ego[:, 1]) <= 52)
    xyz = xyz_ego[inside]
    order = np.argsort(xyz[:, 2], kind="stable")
    fig, ax = plt.subplots(figsize=(7, 9))
    if colour == "height":
        ax.set_facecolor("#202020")
        drawn = ax.scatter(
            -xyz[order, 1], xyz[order, 0], c=xyz[order, 2], cmap="viridis", vmin=-0.5, vmax=3.0, s=0.6,
            marker=".", linewidths=0,
        )  # fmt: skip
        fig.colorbar(drawn, ax=ax, shrink=0.5, label="height above the ego frame (m)")
    elif colour == "rgb":
        colours = np.full((len(xyz), 3), 0.5) if rgb is None else np.asarray(rgb)[inside] / 255.0
        ax.set_facecolor("black")
        ax.scatter(-xyz[order, 1], xyz[order, 0], c=colours[order], s=0.3, marker=".", linewidths=0)
    else:
        raise ValueError(f"colour must be 'height' or 'rgb', not {colour!r}")
    if truth is not None and truth.map_elements is not None and sample in truth.map_elements:
        elements = truth.map_elements[sample]
        for points, label in zip(elements.points_m, elements.labels, strict=True):
            colour = CLASS_COLOURS[MAP_CLASSES[int(label)]]
            ax.plot(-points[:, 1], points[:, 0], color=colour, lw=1.2, alpha=0.9)
    ax.plot([-15, 15, 15, -15, -15], [-30, -30, 30, 30, -30], color="white", lw=0.6, ls=":")
    ax.plot([0], [0], marker="^", color="white")
    ax.set_aspect("equal")
    ax.set_xlim(-52, 52)
    ax.set_ylim(-52, 52)
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(title or f"prior patch, {len(xyz)} points: {sample[0][:8]} @ {sample[1]}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_report(
    report: EvaluationReport,
    out_dir: Path,
    truth: GroundTruth | None = None,
    runs: Sequence[tuple[str, Predictions]] = (),
    bev_samples: int = 2,
) -> list[Path]:
    """Write `metrics.json`, `metrics.md`, PR curves per run and subset, and BEV views of a few samples.

    Args:
        report: the evaluation.
        out_dir: created if missing.
        truth: the ground truth (needed for BEV views).
        runs: the runs' predictions (needed for BEV views).
        bev_samples: BEV views per run, of samples spread evenly over the evaluated ones.

    Returns:
        The files written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    json_path = out_dir / "metrics.json"
    json_path.write_text(json.dumps(report_to_json(report), indent=1, allow_nan=False))
    written.append(json_path)
    md_path = out_dir / "metrics.md"
    md_path.write_text(report_markdown(report))
    written.append(md_path)
    for result in report.results:
        if result.num_samples == 0:
            continue
        path = plot_pr_curves(result, out_dir / f"pr_{_safe(result.run)}_{_safe(result.subset)}.png")
        if path is not None:
            written.append(path)
    if truth is not None and bev_samples > 0 and report.samples:
        picks = np.unique(np.linspace(0, len(report.samples) - 1, bev_samples).round().astype(int))
        for name, predictions in runs:
            for index in picks:
                sample = report.samples[int(index)]
                path = out_dir / f"bev_{_safe(name)}_{sample[0][:8]}_{sample[1]}.png"
                written.append(plot_bev(sample, truth, predictions, path))
    return written
