"""`priormap compact`: write merged layers (0.2 m voxels over many traversals) into a map store."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from priormap_apps.cli.common import add_setting_argument, parse_tiles, validated_settings
from priormap_apps.cli.serve import MAPTILE


def register(subparsers: Any) -> None:
    """Add the `compact` command."""
    compact = subparsers.add_parser(
        "compact",
        help="merge each tile's traversal layers into one layer of 0.2 m voxels (incremental)",
        description=(
            "Works on the store directly, beside running services (they pick the result up on their next "
            "catalog reload). S3 settings come from the PRIORMAP_MAPTILE_ environment, as for the service."
        ),
    )
    add_setting_argument(
        compact, "--store", MAPTILE, "store", "map store: a local directory or s3://bucket/prefix"
    )
    compact.add_argument("--city", default="", help="only this city (default: every city)")
    compact.add_argument(
        "--tile", action="append", default=[], help="only tile TX,TY of --city (repeatable; default: all)"
    )
    compact.add_argument(
        "--min-new-layers",
        type=int,
        default=1,
        help="compact a tile with at least this many uncovered layers",
    )
    compact.add_argument(
        "--full", action="store_true", help="merge from the traversal layers, not incrementally"
    )
    compact.add_argument("--json", action="store_true", help="machine-readable output")
    compact.set_defaults(run=_compact)
    migrate = subparsers.add_parser(
        "migrate",
        help="rewrite traversal layers an older map format stored (before row bands) in today's row order",
        description=(
            "Each layer stored by x alone is written again by 5 m band of y, and its traversal's manifest "
            "switched atomically; a traversal committed again meanwhile is left for the next run. Works on "
            "the store beside running services, like compact."
        ),
    )
    add_setting_argument(
        migrate, "--store", MAPTILE, "store", "map store: a local directory or s3://bucket/prefix"
    )
    migrate.add_argument("--city", default="", help="only this city (default: every city)")
    migrate.add_argument("--json", action="store_true", help="machine-readable output")
    migrate.set_defaults(run=_migrate)


def _migrate(args: argparse.Namespace) -> int:
    from priormap_maptile.main import open_store
    from priormap_maptile.service import MapTileService
    from priormap_maptile.settings import load_settings

    settings = validated_settings(load_settings, "PRIORMAP_MAPTILE_", store=args.store)
    service = MapTileService(open_store(settings, create=False), cache_bytes=0, read_threads=1)
    try:
        results = service.rewrite_unbanded(args.city)
    finally:
        service.close()
    if args.json:
        fields = ("traversal_id", "layers", "points", "skipped", "seconds")
        print(json.dumps([{f: getattr(r, f) for f in fields} for r in results]))
        return 0
    for r in results:
        state = "skipped: committed again meanwhile" if r.skipped else f"{r.layers} layers, {r.points} points"
        print(f"traversal {r.traversal_id}: {state}, {r.seconds:.2f} s")
    if not results:
        print("nothing to rewrite: every layer is stored in bands")
    return 0


def _compact(args: argparse.Namespace) -> int:
    from priormap_maptile.main import open_store
    from priormap_maptile.service import MapTileService
    from priormap_maptile.settings import load_settings

    tiles = parse_tiles(args.city, args.tile) or None
    settings = validated_settings(load_settings, "PRIORMAP_MAPTILE_", store=args.store)
    service = MapTileService(open_store(settings, create=False), cache_bytes=0, read_threads=1)
    try:
        start = time.perf_counter()
        results = service.compact(args.city, min_new_layers=args.min_new_layers, full=args.full, tiles=tiles)
        elapsed = time.perf_counter() - start
    finally:
        service.close()
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "city": r.tile.city,
                        "tx": r.tile.tx,
                        "ty": r.tile.ty,
                        "action": r.action,
                        "traversals": r.traversal_count,
                        "merged_traversals": r.merged_traversals,
                        "voxels": r.voxel_count,
                        "seconds": round(r.seconds, 4),
                    }
                    for r in results
                ]
            )
        )
        return 0
    for r in results:
        print(
            f"tile {r.tile}: {r.action}, {r.traversal_count} traversals (+{r.merged_traversals} merged), "
            f"{r.voxel_count} voxels, {r.seconds:.2f} s"
        )
    print(f"{len(results)} tiles compacted in {elapsed:.1f} s")
    return 0
