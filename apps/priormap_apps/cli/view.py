"""`priormap view`: a recording of a drive — cameras, prior, boxes and map, on one timeline.

`--out X.rrd` writes a Rerun recording, `--out X.mcap` an MCAP file of Foxglove messages.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from priormap_apps.cli.common import READ_TOKEN, add_token_argument

PRIOR_RANGE_M = 51.2
OPEN_WITH = {".rrd": "open it with `rerun {}`", ".mcap": "open {} in Foxglove"}


def register(subparsers: Any) -> None:
    """Add the `view` command."""
    p = subparsers.add_parser("view", help="write a Rerun (.rrd) or Foxglove (.mcap) recording of a drive")
    p.add_argument("--data", type=Path, required=True, help="dataset root holding split directories")
    p.add_argument("--split", default="val", help="split directory under --data")
    p.add_argument("--log", required=True, help="the drive (a log id of the split)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--store", type=Path, default=None, help="local map store for the prior (omit: none)")
    source.add_argument(
        "--maptile", default=None, help="map-tile service host:port for the prior (omit: none)"
    )
    add_token_argument(p, READ_TOKEN, "map-tile read token for --maptile")
    p.add_argument(
        "--predictions", type=Path, default=None, help="a predictions directory to show (omit: none)"
    )
    p.add_argument("--interval", type=int, default=1, help="every n-th LiDAR sweep")
    p.add_argument("--max-frames", type=int, default=0, help="at most this many sweeps (0: all)")
    p.add_argument(
        "--out", type=Path, required=True, help="the file to write: .rrd (Rerun) or .mcap (Foxglove)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Check the inputs, then record."""
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.errors import InvalidArgument, NotFound
    from priormap_apps.recording import DriveSource, record_drive
    from priormap_apps.recording_mcap import record_drive_mcap

    writers = {".rrd": record_drive, ".mcap": record_drive_mcap}
    if args.out.suffix not in writers:
        raise InvalidArgument(
            "out", f"{args.out.name}: the file must end in .rrd (Rerun) or .mcap (Foxglove)"
        )
    if not (args.data / args.split).is_dir():
        raise NotFound("data", f"no split directory {args.data / args.split}")
    if args.interval <= 0 or args.max_frames < 0:
        raise InvalidArgument("interval", "--interval must be > 0 and --max-frames >= 0")
    reader = AV2Reader(args.data, args.split, ReaderConfig(read_images=False, read_depth=False))
    if args.log not in reader.log_ids():
        raise NotFound("log", f"{args.log} is not a log of {args.data / args.split}")
    predictions = None
    if args.predictions is not None:
        from priormap_apps.evaluation.predictions import read_predictions

        predictions = read_predictions(args.predictions)
    prior, close = _prior_source(args)
    try:
        source = DriveSource(
            reader,
            args.log,
            prior=prior,
            predictions=predictions,
            interval=args.interval,
            max_frames=args.max_frames,
        )
        done = writers[args.out.suffix](source, args.out)
    finally:
        close()
    print(
        f"wrote {done.path}: {done.frames} sweeps, {done.images} images, {done.prior_points} prior points, "
        f"{done.predicted_boxes} predicted boxes ({OPEN_WITH[args.out.suffix].format(done.path)})"
    )
    return 0


def _prior_source(args: argparse.Namespace) -> tuple[Any, Any]:
    """(sample -> patch, close) from --store or --maptile, or (None, no-op)."""
    from priormap.errors import NotFound
    from priormap.retrieval import PatchQuery

    def query(sample: Any) -> PatchQuery:
        return PatchQuery(
            city=sample.city_name,
            city_T_ego=sample.city_T_ego,
            range_m=PRIOR_RANGE_M,
            query_time_ns=sample.timestamp_ns,
            current_log_id=sample.log_id,  # a drive never sees itself, as in training and evaluation
            columns=("xyz_ego", "rgb"),
        )

    if args.store is not None:
        from priormap_maptile.service import MapTileService
        from priormap_maptile.store import MapStore

        if not args.store.is_dir():
            raise NotFound("store", f"no map store at {args.store}")
        service = MapTileService(MapStore(str(args.store), create=False))
        return (lambda s: service.get_patch(query(s))), service.close
    if args.maptile is not None:
        from priormap_client import MapTileClient

        client = MapTileClient(args.maptile, token=args.token or "")
        return (lambda s: client.get_patch(query(s))), client.close
    return None, lambda: None
