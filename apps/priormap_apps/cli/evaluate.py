"""`priormap eval`: score a predictions directory (and optionally a baseline) on an AV2-layout split."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from priormap_apps.cli.common import READ_TOKEN, add_token_argument

if TYPE_CHECKING:
    from priormap_apps.evaluation.bootstrap import BootstrapSettings
    from priormap_apps.evaluation.groundtruth import GroundTruth
    from priormap_apps.evaluation.predictions import Predictions
    from priormap_apps.evaluation.predictions_columns import SampleId
    from priormap_apps.evaluation.runner import EvalSettings


def register(subparsers: Any) -> None:
    """Add the `eval` command."""
    parser = subparsers.add_parser(
        "eval",
        help="evaluate detection (AV2 CDS/mAP) and map (Chamfer mAP) predictions",
        description="Evaluate a predictions directory against the ground truth of a split; with --baseline, "
        "both runs on the same samples side by side; with --maptile or --store, also on the overlap-k "
        "coverage subsets of the prior map's catalog.",
    )
    parser.add_argument("--predictions", required=True, type=Path, help="predictions directory P/")
    parser.add_argument("--data", required=True, type=Path, help="dataset root holding split directories")
    parser.add_argument("--split", default="val", help="split directory under --data (default: val)")
    catalog = parser.add_mutually_exclusive_group()
    catalog.add_argument("--maptile", help="gRPC address of the map-tile service (for coverage subsets)")
    catalog.add_argument("--store", type=Path, help="map store directory (for coverage subsets)")
    add_token_argument(parser, READ_TOKEN, "map-tile read token for --maptile")
    parser.add_argument("--out", type=Path, help="report directory (default: P/eval)")
    parser.add_argument(
        "--baseline", type=Path, help="a second predictions directory, e.g. without the prior"
    )
    parser.add_argument(
        "--samples",
        choices=("predictions", "protocol"),
        default="predictions",
        help="which samples to evaluate. predictions (default): those every run lists. protocol: those "
        "StreamMapNet's AV2 map benchmark evaluates: the split's logs sorted by id, less the logs it "
        "skips, each log's sweeps with an image of every ring camera within 25 ms, all concatenated, "
        "then every 5th; a sample a run does not list counts as one without predictions",
    )
    parser.add_argument(
        "--no-roi", action="store_true", help="detection: do not restrict boxes to the map ROI"
    )
    parser.add_argument("--range", dest="range_m", type=float, default=50.0, help="detection range, m")
    parser.add_argument("--overlap", type=int, nargs="+", default=[1, 2], help="k of the coverage subsets")
    parser.add_argument("--bev", type=int, default=2, help="BEV images per run (0: none)")
    parser.add_argument("--jobs", type=int, default=1, help="av2 worker processes (1: in process)")
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=0,
        metavar="B",
        help="with --baseline: B paired block-bootstrap resamples of the map-mAP difference (0: none)",
    )
    parser.add_argument(
        "--block", type=int, default=5, help="bootstrap: consecutive samples of one log per block (default 5)"
    )
    parser.add_argument("--bootstrap-seed", type=int, default=0, help="bootstrap: seed of the resampling")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate, write the report, print the main table; returns the exit code."""
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.data.splits import protocol_index
    from priormap.errors import InvalidArgument
    from priormap_apps.evaluation.bootstrap import BootstrapSettings
    from priormap_apps.evaluation.coverage import catalog_from_address, catalog_from_store
    from priormap_apps.evaluation.detection import DetectionEvalConfig
    from priormap_apps.evaluation.predictions import read_predictions
    from priormap_apps.evaluation.report import markdown_table, write_report
    from priormap_apps.evaluation.runner import ALL, EvalSettings, evaluate_runs

    bootstrap = None
    if args.bootstrap:
        if args.baseline is None:
            raise InvalidArgument("bootstrap", "needs --baseline: it resamples a difference of two runs")
        bootstrap = BootstrapSettings(resamples=args.bootstrap, block=args.block, seed=args.bootstrap_seed)
    runs = [("predictions", read_predictions(args.predictions))]
    if args.baseline is not None:
        runs.insert(0, ("baseline", read_predictions(args.baseline)))
    if bootstrap is not None and any(p.map_elements is None for _, p in runs):
        raise InvalidArgument("bootstrap", "both runs need map predictions")
    reader = AV2Reader(
        args.data,
        args.split,
        ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=True),
    )
    samples = None
    if args.samples == "protocol":
        samples = [(key.log_id, key.timestamp_ns) for key in protocol_index(reader)]
        if not samples:
            raise InvalidArgument(
                "samples",
                f"split {args.split} has no protocol sample: no sweep of the logs it keeps has an image "
                "of every ring camera",
            )
    catalog = None
    if args.maptile:
        catalog = catalog_from_address(args.maptile, token=args.token)
    elif args.store is not None:
        catalog = catalog_from_store(args.store)
    settings = EvalSettings(
        detection=DetectionEvalConfig(max_range_m=args.range_m, roi=not args.no_roi, n_jobs=args.jobs),
        overlap_ks=tuple(args.overlap),
    )
    report, truth = evaluate_runs(runs, reader, settings, catalog, samples, progress=sys.stderr.isatty())
    out_dir = args.out if args.out is not None else args.predictions / "eval"
    written = write_report(report, out_dir, truth, runs, bev_samples=args.bev)
    resampled: list[str] = []
    if bootstrap is not None:
        path, resampled = _write_bootstrap(runs, truth, report.samples, settings, bootstrap, out_dir)
        written.append(path)

    names = [name for name, _ in runs]
    print(markdown_table([(name, report.result(name, ALL)) for name in names], delta=len(names) > 1))
    for subset in report.subsets:
        if subset != ALL:
            rows = [(f"{subset}: {name}", report.result(name, subset)) for name in names]
            print(markdown_table(rows, counts=True))
    for line in resampled:
        print(line)
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"wrote {len(written)} files to {out_dir}", file=sys.stderr)
    return 0


def _write_bootstrap(
    runs: Sequence[tuple[str, Predictions]],
    truth: GroundTruth,
    samples: Sequence[SampleId],
    settings: EvalSettings,
    bootstrap: BootstrapSettings,
    out_dir: Path,
) -> tuple[Path, list[str]]:
    """Resample the map-mAP difference of predictions against baseline: bootstrap.json, and lines to print.

    `run` has checked that both runs have map predictions, so the ground truth has map elements too.
    """
    from priormap_apps.evaluation.bootstrap import paired_map_bootstrap

    (_, baseline), (_, predictions) = runs
    if baseline.map_elements is None or predictions.map_elements is None or truth.map_elements is None:
        raise AssertionError("checked in run: both runs have map predictions")
    result = paired_map_bootstrap(
        baseline.map_elements,
        predictions.map_elements,
        truth.map_elements,
        samples,
        settings.mapping,
        bootstrap,
    )
    level = f"{100 * bootstrap.level:g} %"
    delta, share = result.delta, 100 * result.share_above_zero
    lines = [
        f"\nmap mAP, predictions - baseline: {delta.value:+.3f}, {level} interval "
        f"[{delta.low:+.3f}, {delta.high:+.3f}]; above zero in {share:.0f} % of {bootstrap.resamples} "
        f"resamples ({result.num_blocks} blocks of up to {bootstrap.block} samples)"
    ]
    for name, spread in result.ap_delta.items():
        lines.append(f"  AP {name}: {spread.value:+.3f} [{spread.low:+.3f}, {spread.high:+.3f}]")
    path = out_dir / "bootstrap.json"
    path.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return path, lines
