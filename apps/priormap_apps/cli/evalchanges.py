"""`priormap eval-changes`: map change detection scored against a world's scheduled changes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `eval-changes` command."""
    parser = subparsers.add_parser(
        "eval-changes",
        help="ingest a world with scheduled changes in time order and score the changes the map found",
        description="Start a map-tile service on a fresh store under --out, ingest every log of --world in "
        "time order through the map builder (each log compared with the prior of its tiles and committed "
        "with the changes it found), read the changes back over REST and score them against world.json: "
        "precision and recall of changed tiles and of changed area at 0.5 m per change kind, and the "
        "latency from the first log that saw a change to its flag. Writes changes.json, changes.md and "
        "changes.png. The world comes from `priormap world --changes`.",
    )
    parser.add_argument("--world", required=True, type=Path, help="world directory (with changes)")
    parser.add_argument("--out", required=True, type=Path, help="store, logs and report directory")
    parser.add_argument("--backend", default="planesweep", help="reconstruction backend (planesweep, oracle)")
    parser.add_argument(
        "--features",
        default="none",
        choices=("none", "oracle-semantic"),
        help="per-point features of the layers (oracle-semantic: what an oracle-prior model reads)",
    )
    parser.add_argument("--frame-stride", type=int, default=2, help="every n-th timestamp of each log")
    parser.add_argument("--planes", type=int, default=32, help="plane-sweep depth hypotheses (as the demo)")
    parser.add_argument("--max-frames", type=int, default=0, help="at most this many timestamps (0: all)")
    parser.add_argument(
        "--compact-every",
        type=int,
        default=0,
        help="compact the map after every k-th log, so a drive reads its tiles' merged voxels and the "
        "layers since, not every earlier drive's layers (0: never)",
    )
    parser.add_argument(
        "--build-cache",
        type=Path,
        default=None,
        help="keep each drive's build here and reuse it in a later run with the same world, options and "
        "builder, so a detector change is re-scored without reconstructing again (default: none)",
    )
    parser.add_argument(
        "--detector",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="change detector thresholds (fields of ChangeConfig, e.g. min_through_views=3); default: "
        "the map builder's",
    )
    parser.set_defaults(run=run)


def detector_config(pairs: list[str]) -> Any:
    """A `ChangeConfig` with the KEY=VALUE fields set (None when there are none).

    Raises:
        InvalidArgument: a pair is malformed, names no field, or its value is not of the field's type.
    """
    import dataclasses

    from priormap.errors import InvalidArgument
    from priormap_mapbuilder.changes import ChangeConfig

    if not pairs:
        return None
    defaults = ChangeConfig()
    fields = {f.name for f in dataclasses.fields(ChangeConfig)}
    values: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in fields:
            raise InvalidArgument("detector", f"{pair!r}: want KEY=VALUE with KEY one of {sorted(fields)}")
        kind = type(getattr(defaults, key))
        try:
            values[key] = kind(text) if kind is not int else int(text, 10)
        except ValueError as err:
            raise InvalidArgument("detector", f"{pair!r}: {key} takes a {kind.__name__}") from err
    try:
        return dataclasses.replace(defaults, **values)
    except InvalidArgument as err:  # a value out of the field's range: say which flag it came from
        raise InvalidArgument("detector", f"{' '.join(pairs)}: {err.message}") from err


def run(args: argparse.Namespace) -> int:
    """Run the ingest and the scoring; print the tables; returns the exit code."""
    from priormap.errors import InvalidArgument
    from priormap_apps.evaluation.change_run import report_markdown, run_change_eval
    from priormap_mapbuilder.builder import IngestOptions

    if args.frame_stride < 1 or args.max_frames < 0:
        raise InvalidArgument("frame_stride", "need --frame-stride >= 1 and --max-frames >= 0")
    if args.compact_every < 0:
        raise InvalidArgument("compact_every", f"must be >= 0, got {args.compact_every}")
    if args.build_cache is not None and args.build_cache.exists() and not args.build_cache.is_dir():
        raise InvalidArgument("build_cache", f"{args.build_cache} is not a directory")
    if not (args.world / "world.json").is_file():
        raise InvalidArgument("world", f"{args.world} has no world.json")
    options = IngestOptions(
        reconstruction=args.backend,
        features=args.features,
        frame_stride=args.frame_stride,
        max_frames=args.max_frames,
    )
    figures = run_change_eval(
        args.world,
        args.out,
        options,
        planes=args.planes,
        compact_every=args.compact_every,
        build_cache=args.build_cache,
        detector=detector_config(args.detector),
    )
    print(report_markdown(figures))
    print(json.dumps({"out": str(args.out)}))
    return 0
