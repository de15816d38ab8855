"""`priormap replay` and `priormap load`: simulated vehicles streaming recorded drives to perception."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from priormap_apps.cli.common import INFERENCE_TOKEN, add_token_argument


def register(subparsers: Any) -> None:
    """Add the fleet commands."""
    replay = subparsers.add_parser("replay", help="replay logs through the perception service and score them")
    _common(replay)
    replay.add_argument("--out", required=True, help="predictions directory to write")
    replay.add_argument(
        "--rate", type=float, default=2.0, help="frames per second per vehicle (0: no pacing)"
    )
    replay.add_argument("--eval", action="store_true", help="score the predictions with `priormap eval`")
    replay.set_defaults(run=_replay)

    load = subparsers.add_parser(
        "load", help="N concurrent vehicle streams for a bounded time; latency split"
    )
    _common(load)
    load.add_argument("--duration", type=float, default=30.0, help="seconds of load")
    load.add_argument(
        "--rate", type=float, default=0.0, help="frames per second per vehicle (0: closed loop)"
    )
    load.add_argument("--out", help="write the JSON report here")
    load.set_defaults(run=_load)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--perception",
        default=os.environ.get("PRIORMAP_PERCEPTION_ADDR", "127.0.0.1:50061"),
        help="gRPC address of the perception service (env PRIORMAP_PERCEPTION_ADDR)",
    )
    add_token_argument(parser, INFERENCE_TOKEN, "perception inference token")
    parser.add_argument("--data", required=True, help="dataset root (AV2 layout)")
    parser.add_argument("--split", default="val", help="split directory under --data")
    parser.add_argument("--logs", nargs="+", help="logs to replay (default: every log of the split)")
    parser.add_argument("--vehicles", type=int, default=1, help="concurrent simulated vehicles")
    parser.add_argument("--interval", type=int, default=5, help="keep every n-th sweep (5: 2 Hz)")
    parser.add_argument("--limit", type=int, default=0, help="frames per log (0: all)")
    parser.add_argument("--no-prior", action="store_true", help="camera-only")


def _runs(args: argparse.Namespace) -> list[Any]:
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.errors import InvalidArgument
    from priormap_apps.replay import VehicleRun, frames_of_log

    if args.vehicles < 1:
        raise InvalidArgument("vehicles", "must be >= 1")
    logs = args.logs or AV2Reader(Path(args.data), args.split, ReaderConfig(read_images=False)).log_ids()
    if not logs:
        raise InvalidArgument("logs", f"no logs in split {args.split}")
    frames = {log: frames_of_log(Path(args.data), args.split, log, args.interval, args.limit) for log in logs}
    # Vehicle i drives log i mod L: every log is covered once before any is repeated.
    return [VehicleRun(f"vehicle-{i:03d}", frames[logs[i % len(logs)]]) for i in range(max(args.vehicles, 1))]


def _print_report(report: Any) -> None:
    r = report
    print(
        f"{r.vehicles} vehicles, {r.frames} frames in {r.seconds:.1f} s: {r.frames_per_s:.2f} frames/s, "
        f"latency p50 {r.latency_p50_ms:.0f} ms, p99 {r.latency_p99_ms:.0f} ms, {r.errors} errors"
    )
    print(
        f"  split per frame: model {r.server_model_ms:.0f} ms, prior fetch {r.server_prior_ms:.0f} ms, "
        f"batch queue {r.server_queue_ms:.0f} ms, plumbing (decode, transport) {r.plumbing_ms:.0f} ms; "
        f"mean batch {r.mean_batch_size:.2f}; prior used on {100 * r.prior_used_fraction:.0f}% of frames"
    )


def _replay(args: argparse.Namespace) -> int:
    from priormap_apps.replay import replay, write_predictions

    runs = _runs(args)
    report = replay(args.perception, runs, rate_hz=args.rate, use_prior=not args.no_prior, token=args.token)
    _print_report(report)
    out = write_predictions(
        runs,
        Path(args.out),
        model=f"perception@{args.perception}",
        prior="none" if args.no_prior else "map-tile service",
        split=args.split,
        config={"vehicles": args.vehicles, "rate_hz": args.rate},
    )
    print(f"predictions in {out}")
    if args.eval:
        from priormap_apps.cli.main import main

        code = main(["eval", "--predictions", str(out), "--data", args.data, "--split", args.split])
        if code != 0:
            return code
    return 0 if report.errors == 0 else 1


def _load(args: argparse.Namespace) -> int:
    from priormap_apps.replay import replay

    runs = _runs(args)
    report = replay(
        args.perception,
        runs,
        rate_hz=args.rate,
        use_prior=not args.no_prior,
        token=args.token,
        duration_s=args.duration,
        loop=True,
    )
    _print_report(report)
    if args.out:
        Path(args.out).write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    return 0 if report.errors == 0 else 1
