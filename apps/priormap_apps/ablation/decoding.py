"""One checkpoint scored under several box decodings: how much of a detection score is the decoder's.

The same trained weights give different detection metrics depending on how boxes are ranked and thinned
at inference (`BoxDecoding`: the score's power on the centerness, circle suppression by a fixed or a
size-scaled radius). A sweep predicts a split once per decoding of a grid, evaluates every decoding on
the same samples in one report, and writes a table and a plot. Training noise does not enter: every
row is the same checkpoint, so the differences are the decoder's alone.

Layout of OUT:
    predictions/<name>/   one predictions directory per decoding (`meta.json` records it)
    eval/                 the evaluator's report over all decodings (metrics.json, metrics.md)
    decoding.json, decoding.md, decoding.png
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from priormap.errors import InvalidArgument
from priormap_apps.evaluation.matches import PooledMatches
from priormap_perception.model.decode import BoxDecoding

Say = Callable[[str], None]


def decoding_name(decoding: BoxDecoding) -> str:
    """A directory-safe name, e.g. `power1-radius2-scale0` (`-boxes300`, `-fuse1`, `-vote0.5` when set)."""
    name = f"power{decoding.quality_power:g}-radius{decoding.nms_radius_m:g}-scale{decoding.nms_size_scale:g}"
    name += f"-boxes{decoding.max_boxes}" if decoding.max_boxes else ""
    name += f"-fuse{decoding.fuse_centers:g}" if decoding.fuse_centers else ""
    return name + (f"-vote{decoding.vote:g}" if decoding.vote else "")


def decoding_grid(
    quality_powers: Sequence[float],
    nms_radii_m: Sequence[float],
    nms_size_scales: Sequence[float],
    max_boxes: Sequence[int] = (0,),
    fuse_centers: Sequence[float] = (0.0,),
    votes: Sequence[float] = (0.0,),
) -> tuple[BoxDecoding, ...]:
    """Every combination, SparseDrive's own decoding first when the grid holds it.

    Raises:
        InvalidArgument: an empty list, a repeated value or a value `BoxDecoding` refuses.
    """
    for name, values in (
        ("quality_power", quality_powers),
        ("nms_radius_m", nms_radii_m),
        ("nms_size_scale", nms_size_scales),
        ("max_boxes", max_boxes),
        ("fuse_centers", fuse_centers),
        ("vote", votes),
    ):
        if not values or len(set(values)) != len(values):
            raise InvalidArgument(name, f"needs distinct values, got {list(values)}")
    axes = (quality_powers, nms_radii_m, nms_size_scales, max_boxes, fuse_centers, votes)
    grid = [BoxDecoding(*values) for values in itertools.product(*axes)]
    return tuple(sorted(grid, key=lambda d: d != BoxDecoding()))


@dataclass(frozen=True)
class DecodingRow:
    """One decoding's detection metrics: av2's summary, and its assignment pooled over the classes."""

    name: str
    decoding: BoxDecoding
    cds: float
    map: float
    mate: float
    pooled: PooledMatches

    def to_json(self) -> dict[str, Any]:
        """A JSON object (NaN as null)."""

        def num(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {
            "name": self.name,
            "decoding": self.decoding.to_json(),
            "CDS": num(self.cds),
            "mAP": num(self.map),
            "mATE": num(self.mate),
            "boxes": self.pooled.num_dt,
            "pooled": self.pooled.to_json(),
        }


def sweep_decodings(
    checkpoint: Path,
    world: Path,
    out: Path,
    grid: Sequence[BoxDecoding],
    *,
    split: str = "val",
    log_ids: list[str] | None = None,
    interval: int = 5,
    store: Path | None = None,
    largest_k: int = 0,
    say: Say = print,
) -> list[DecodingRow]:
    """Predict `split` once per decoding, evaluate all on the same samples, write the report to `out`.

    Predictions already in `out/predictions/<name>/` with the same decoding are reused, so an
    interrupted sweep resumes.
    """
    from priormap.data.av2_reader import AV2Reader
    from priormap_apps.ablation.predict import predict_decodings
    from priormap_apps.evaluation.predictions import read_predictions
    from priormap_apps.evaluation.report import write_report
    from priormap_apps.evaluation.runner import ALL, evaluate_runs

    directories = {decoding_name(d): out / "predictions" / decoding_name(d) for d in grid}

    def done(decoding: BoxDecoding) -> bool:
        meta = directories[decoding_name(decoding)] / "meta.json"
        return (
            meta.is_file()
            and json.loads(meta.read_text())["config"].get("box_decoding") == decoding.to_json()
        )

    todo = {directories[decoding_name(d)]: (decoding_name(d), d) for d in grid if not done(d)}
    if todo:  # one pass of the model, decoded once per missing decoding
        summary = predict_decodings(
            checkpoint,
            world,
            todo,
            prior="none" if store is None else f"store {store.name}",
            store=store,
            largest_k=largest_k,
            interval=interval,
            split=split,
            log_ids=log_ids,
        )
        say(f"predict {len(todo)} decodings: {summary.samples} samples in {summary.seconds:.1f} s")
    runs = [(name, read_predictions(directory)) for name, directory in directories.items()]
    report, truth = evaluate_runs(runs, AV2Reader(world, split))
    write_report(report, out / "eval", truth, runs, bev_samples=0)
    rows = []
    for decoding, (name, _) in zip(grid, runs, strict=True):
        detection = report.result(name, ALL).detection
        if detection is None or detection.pooled is None:
            raise InvalidArgument("split", f"{split} has no evaluated boxes to score the decodings on")
        rows.append(
            DecodingRow(name, decoding, detection.cds, detection.map, detection.mate, detection.pooled)
        )
    payload = {
        "format": "priormap-decoding/1",
        "checkpoint": str(checkpoint),
        "split": split,
        "samples": len(report.samples),
        "rows": [r.to_json() for r in rows],
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "decoding.json").write_text(json.dumps(payload, indent=1, allow_nan=False))
    (out / "decoding.md").write_text(decoding_markdown(rows, len(report.samples), split))
    plot_decodings(rows, out / "decoding.png")
    say(f"report: {out / 'decoding.md'}, decoding.json, decoding.png, eval/")
    return rows


def _cell(value: float, fmt: str = ".3f") -> str:
    return "n/a" if math.isnan(value) else format(value, fmt)


def decoding_markdown(rows: Sequence[DecodingRow], samples: int, split: str) -> str:
    """The table: one line per decoding, with its change in mAP against the first (SparseDrive's)."""
    base = rows[0]
    thresholds_m = base.pooled.thresholds_m
    thresholds = " / ".join(f"{t:g}" for t in thresholds_m)
    tp = 2 if len(thresholds_m) > 2 else len(thresholds_m) - 1
    lines = [
        "# One checkpoint, several box decodings",
        "",
        f"{samples} samples of `{split}`; the same weights in every row. Power: the score's power on the "
        "centerness; radius and scale: circle suppression within the radius, widened to scale x half the "
        f"better box's larger extent. Recall per threshold ({thresholds} m); precision and P(TP > FP) "
        f"at {thresholds_m[tp]:g} m.",
        "",
        "| power | radius m | scale | top-k | fuse | vote | det mAP | ΔmAP | CDS | mATE | boxes | recall "
        "| precision | P(TP > FP) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---|---:|---:|",
    ]
    for r in rows:
        d = r.decoding
        cells = [f"{d.quality_power:g}", f"{d.nms_radius_m:g}", f"{d.nms_size_scale:g}"]
        cells += [str(d.max_boxes or "model"), f"{d.fuse_centers:g}", f"{d.vote:g}", _cell(r.map)]
        p = r.pooled
        cells += [_cell(r.map - base.map, "+.3f"), _cell(r.cds), _cell(r.mate, ".2f"), str(p.num_dt)]
        cells += [" / ".join(_cell(v, ".2f") for v in p.recall), _cell(p.precision[tp])]
        cells.append(_cell(p.separation[tp], ".2f"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_decodings(rows: Sequence[DecodingRow], path: Path) -> Path:
    """Detection mAP and CDS per decoding, and the boxes each keeps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [
        f"p{r.decoding.quality_power:g} r{r.decoding.nms_radius_m:g} s{r.decoding.nms_size_scale:g}"
        + (f" k{r.decoding.max_boxes}" if r.decoding.max_boxes else "")
        + (f" f{r.decoding.fuse_centers:g}" if r.decoding.fuse_centers else "")
        + (f" v{r.decoding.vote:g}" if r.decoding.vote else "")
        for r in rows
    ]
    x = range(len(rows))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(max(6.0, 0.6 * len(rows) + 2), 6), sharex=True)
    width = 0.4
    top.bar([i - width / 2 for i in x], [r.map for r in rows], width, label="det mAP")
    top.bar([i + width / 2 for i in x], [r.cds for r in rows], width, label="CDS")
    top.axhline(rows[0].map, color="grey", linewidth=0.8, linestyle="--")
    top.set_ylabel("score")
    top.legend(loc="upper left")
    top.set_title("One checkpoint, several box decodings (p: centerness power, r: radius m, s: size scale)")
    bottom.bar(list(x), [r.pooled.num_dt for r in rows], color="tab:grey")
    bottom.set_ylabel("boxes kept")
    bottom.set_xticks(list(x), labels, rotation=45, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
