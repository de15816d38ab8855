"""`priormap eval-prior`: accuracy and completeness of prior-map stores against a reference store."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `eval-prior` command."""
    parser = subparsers.add_parser(
        "eval-prior",
        help="compare prior-map stores with a reference store, patch by patch as the model receives them",
        description="For every sample of a split, query each --store and the --reference as the model's "
        "prior is queried (the sample's own log and traversals near it in time excluded), crop to the BEV "
        "square, and report accuracy (map points with a reference point within t) and completeness "
        "(reference points with a map point within t). With a reference built from true depth over the "
        "same drives (e.g. the ablation's oracle store), this measures the reconstruction.",
    )
    parser.add_argument("--store", required=True, type=Path, nargs="+", help="local map store(s) to evaluate")
    parser.add_argument("--labels", nargs="+", default=None, help="names of the stores in the table and plot")
    parser.add_argument("--reference", required=True, type=Path, help="local map store taken as the truth")
    parser.add_argument("--data", required=True, type=Path, help="dataset root holding split directories")
    parser.add_argument("--split", default="val", help="split directory under --data (default: val)")
    parser.add_argument("--logs", nargs="+", default=None, help="only these logs of the split")
    parser.add_argument("--interval", type=int, default=10, help="every n-th LiDAR sweep (default: 10)")
    parser.add_argument(
        "--threshold",
        type=float,
        nargs="+",
        default=None,
        help="distances t in metres (default 0.25 0.5 1 2)",
    )
    parser.add_argument("--half-width", type=float, default=51.2, help="BEV square half width, m")
    parser.add_argument("--out", type=Path, help="write prior_accuracy.json and prior_accuracy.png here")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate every store; print one table; returns the exit code."""
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.data.splits import build_index
    from priormap.errors import InvalidArgument
    from priormap_apps.evaluation.prior import DEFAULT_THRESHOLDS_M, evaluate_prior, plot_prior_accuracy
    from priormap_perception.prior import open_store_provider

    if args.interval < 1:
        raise InvalidArgument("interval", f"must be >= 1, got {args.interval}")
    thresholds = tuple(args.threshold) if args.threshold else DEFAULT_THRESHOLDS_M
    labels = args.labels or [str(store) for store in args.store]
    if len(labels) != len(args.store):
        raise InvalidArgument("labels", f"{len(labels)} labels for {len(args.store)} stores")
    reader = AV2Reader(
        args.data,
        args.split,
        ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=False),
    )
    keys = build_index(reader, args.logs, interval=args.interval)
    samples = [reader.read_sample(k.log_id, k.timestamp_ns) for k in keys]
    reference = open_store_provider(args.reference, 0)
    results = []
    try:
        for label, store in zip(labels, args.store, strict=True):
            provider = open_store_provider(store, 0)
            try:
                results.append(
                    (label, evaluate_prior(samples, provider, reference, thresholds, args.half_width))
                )
            finally:
                provider.service.close()
    finally:
        reference.service.close()
    header = ["store", "points / sample", *(f"acc. {t:g} m" for t in thresholds)]
    header += [*(f"compl. {t:g} m" for t in thresholds), "median error, m"]
    lines = ["| " + " | ".join(header) + " |", "|:---|" + "---:|" * (len(header) - 1)]
    for name, r in results:
        cells = [f"{r.points / max(r.samples, 1):.0f}", *(f"{v:.3f}" for v in (*r.accuracy, *r.completeness))]
        lines.append("| " + " | ".join([name, *cells, f"{r.median_error_m:.2f}"]) + " |")
    print(f"{len(samples)} samples of {args.split}; reference {args.reference}")
    print("\n".join(lines))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        payload = {
            "split": args.split,
            "reference": str(args.reference),
            "samples": [{"log_id": k.log_id, "timestamp_ns": k.timestamp_ns} for k in keys],
            "stores": {
                name: {"store": str(store), **r.to_json()}
                for (name, r), store in zip(results, args.store, strict=True)
            },
        }
        (args.out / "prior_accuracy.json").write_text(json.dumps(payload, indent=1))
        plot_prior_accuracy(results, args.out / "prior_accuracy.png")
        print(f"wrote {args.out / 'prior_accuracy.json'} and prior_accuracy.png")
    return 0
