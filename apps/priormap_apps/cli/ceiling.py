"""`priormap eval-ceiling`: the detection scores a camera rig allows, beside a run's own, on its samples."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `eval-ceiling` command."""
    parser = subparsers.add_parser(
        "eval-ceiling",
        help="score the truth moved by a monocular range error: what a camera model can reach",
        description="On the samples of a predictions directory, score boxes equal to the ground truth but "
        "moved along each camera ray by the range error of a ground-contact error of E px "
        "(r^2 E / (f h) m at range r, f and h of the camera that sees the box at the model's input "
        "size), nearer boxes scored higher; the run's own detections are scored beside them.",
    )
    parser.add_argument("--predictions", required=True, type=Path, help="predictions directory: its samples")
    parser.add_argument("--data", required=True, type=Path, help="dataset root holding split directories")
    parser.add_argument("--split", default="val", help="split directory under --data (default: val)")
    parser.add_argument("--config", default="small", help="perception preset whose input size the model sees")
    parser.add_argument(
        "--pixel-error",
        type=float,
        nargs="+",
        default=[0.25, 0.5, 1.0, 2.0],
        help="ground-contact errors E, px",
    )
    parser.add_argument(
        "--rerank",
        action="store_true",
        help="also score the run's own boxes ranked by their distance to the nearest truth of their class "
        "(what a perfect ranking of them would reach)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the drawn errors")
    parser.add_argument("--range", dest="range_m", type=float, default=50.0, help="detection range, m")
    parser.add_argument("--out", required=True, type=Path, help="report directory")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Score the ceilings and the run; write the report, print the table; returns the exit code."""
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.errors import InvalidArgument
    from priormap_apps.evaluation.ceiling import ceiling_detections, ranked_by_truth
    from priormap_apps.evaluation.detection import DetectionEvalConfig
    from priormap_apps.evaluation.predictions import PredictionMeta, Predictions, read_predictions
    from priormap_apps.evaluation.report import markdown_table, write_report
    from priormap_apps.evaluation.runner import ALL, EvalSettings, evaluate_runs
    from priormap_perception.model.presets import preset

    image_hw = preset(args.config).image_hw
    own = read_predictions(args.predictions)
    if own.detections is None:
        raise InvalidArgument("predictions", f"{args.predictions} has no detections to compare with")
    samples = own.sample_ids()
    reader = AV2Reader(
        args.data,
        args.split,
        ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=True),
    )
    runs = [("predictions", Predictions(own.directory, own.meta, own.detections, None))]
    if args.rerank:
        truth_boxes = ceiling_detections(reader, samples, image_hw, 0.0)
        ranked = ranked_by_truth(own.detections, truth_boxes)
        runs.append(("its boxes, ranked by the truth", Predictions(own.directory, own.meta, ranked, None)))
    for error in args.pixel_error:
        boxes = ceiling_detections(reader, samples, image_hw, error, args.seed)
        meta = PredictionMeta(
            model=f"truth moved by {error:g} px of ground contact at {image_hw[0]}x{image_hw[1]} px",
            prior="none",
            config={"pixel_error": error, "seed": args.seed, "image_hw": list(image_hw)},
            split=args.split,
            samples=samples,
        )
        runs.append((f"ceiling {error:g} px", Predictions(args.out, meta, boxes, None)))
    settings = EvalSettings(detection=DetectionEvalConfig(max_range_m=args.range_m))
    report, truth = evaluate_runs(runs, reader, settings, None, samples, progress=sys.stderr.isatty())
    written = write_report(report, args.out, truth, runs, bev_samples=0)
    print(markdown_table([(name, report.result(name, ALL)) for name, _ in runs]))
    print(f"wrote {len(written)} files to {args.out}", file=sys.stderr)
    return 0
