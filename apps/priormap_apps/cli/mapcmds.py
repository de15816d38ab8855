"""`priormap patch`, `catalog`, `coverage` and `export`: query a running map-tile service."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Any

import numpy as np

from priormap_apps.cli.common import READ_TOKEN, add_token_argument, parse_tiles

DEFAULT_TARGET = os.environ.get("PRIORMAP_MAPTILE_ADDR", "127.0.0.1:50051")


def register(subparsers: Any) -> None:
    """Add the map query commands."""
    patch = subparsers.add_parser("patch", help="fetch a prior-map patch around a pose")
    _common(patch)
    patch.add_argument("--city", required=True, help="city code of the pose")
    patch.add_argument("--x", type=float, required=True, help="ego x in the city frame, m")
    patch.add_argument("--y", type=float, required=True, help="ego y in the city frame, m")
    patch.add_argument("--z", type=float, default=0.0, help="ego z in the city frame, m")
    patch.add_argument("--yaw-deg", type=float, default=0.0, help="ego heading in the city frame, degrees")
    patch.add_argument("--range", dest="range_m", type=float, default=51.2, help="L-infinity half width, m")
    patch.add_argument("--time-ns", type=int, default=0, help="query time (0: no time-window exclusion)")
    patch.add_argument("--log-id", default="", help="current log, excluded")
    patch.add_argument("--exclude", action="append", default=[], help="traversal id to exclude (repeatable)")
    patch.add_argument("--window-s", type=float, default=None, help="exclusion window (default: service's)")
    patch.add_argument("--largest-k", type=int, default=0, help="keep only the k largest layers per tile")
    patch.add_argument("--merge-voxel", type=float, default=0.0, help="merge layers into voxels of this size")
    patch.add_argument("--no-descriptors", action="store_true", help="leave the descriptor column out")
    patch.add_argument(
        "--voxel-columns",
        action="store_true",
        help="also return traversal_count, first_seen_ns and last_seen_ns per point (merged layers' voxels)",
    )
    patch.add_argument("--out", help="write the patch as .npz")
    patch.set_defaults(run=_patch)

    catalog = subparsers.add_parser("catalog", help="list committed traversals")
    _common(catalog)
    catalog.add_argument("--city", default="", help="only this city (default: every city)")
    catalog.set_defaults(run=_catalog)

    coverage = subparsers.add_parser("coverage", help="traversals per tile of a city")
    _common(coverage)
    coverage.add_argument("--city", required=True, help="city code")
    coverage.set_defaults(run=_coverage)

    export = subparsers.add_parser(
        "export",
        help="write tiles or a region of the map as PCD (Autoware's divided map) or PLY",
        description=(
            "Each tile as a vehicle is served it (every traversal merged into voxels, contradicted "
            "points left out), in the city frame. PCD: one file per cell and pointcloud_map_metadata.yaml "
            "for Autoware's map loader; PLY: one file for CloudCompare or Open3D."
        ),
    )
    _common(export)
    export.add_argument("--city", required=True, help="city code")
    export.add_argument("--format", dest="fmt", choices=("pcd", "ply"), default="pcd", help="file format")
    export.add_argument(
        "--tile", action="append", default=[], help="tile TX,TY (repeatable; default: every tile)"
    )
    export.add_argument(
        "--region",
        type=float,
        nargs=4,
        metavar=("X_MIN", "Y_MIN", "X_MAX", "Y_MAX"),
        help="only points in this rectangle of the city frame, m",
    )
    export.add_argument("--voxel", type=float, default=0.2, help="merge voxel edge, m (0: every point)")
    export.add_argument("--cell", type=float, default=50.0, help="PCD cell edge, m; divides the 50 m tile")
    export.add_argument("--out", required=True, help="output directory")
    export.set_defaults(run=_export)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--maptile",
        default=DEFAULT_TARGET,
        help="gRPC address of the map-tile service (env PRIORMAP_MAPTILE_ADDR)",
    )
    add_token_argument(parser, READ_TOKEN, "map-tile read token")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds the call may take")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _patch(args: argparse.Namespace) -> int:
    from priormap.geometry import SE3
    from priormap.retrieval import DEFAULT_EXCLUDE_WINDOW_S, PATCH_COLUMNS, VOXEL_PATCH_COLUMNS, PatchQuery
    from priormap_client import MapTileClient

    pose = SE3.from_yaw(math.radians(args.yaw_deg), np.array([args.x, args.y, args.z]))
    columns = tuple(c for c in PATCH_COLUMNS if not (args.no_descriptors and c == "descriptor"))
    if args.voxel_columns:
        columns += VOXEL_PATCH_COLUMNS
    query = PatchQuery(
        city=args.city,
        city_T_ego=pose,
        range_m=args.range_m,
        query_time_ns=args.time_ns,
        current_log_id=args.log_id,
        exclude_window_s=DEFAULT_EXCLUDE_WINDOW_S if args.window_s is None else args.window_s,
        exclude_traversal_ids=frozenset(args.exclude),
        layer_policy="largest_k" if args.largest_k else "all",
        k=args.largest_k,
        merge_voxel_m=args.merge_voxel,
        columns=columns,
    )
    with MapTileClient(args.maptile, token=args.token, timeout_s=args.timeout) as client:
        start = time.perf_counter()
        patch = client.get_patch(query)
        elapsed = time.perf_counter() - start
    if args.out:
        np.savez(args.out, allow_pickle=False, **patch.columns)
    # A merged layer (tile compaction) stands for the traversals it covers.
    traversals = sorted({t for pl in patch.layers for t in (pl.layer.covers or (pl.layer.traversal_id,))})
    summary = {
        "points": patch.point_count,
        "bytes": patch.nbytes,
        "layers": len(patch.layers),
        "traversals": traversals,
        "excluded": list(patch.excluded_traversal_ids),
        "merged": patch.merged,
        "merged_layers": sum(pl.layer.is_merged for pl in patch.layers),
        "seconds": round(elapsed, 4),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{patch.point_count} points ({patch.nbytes / 1e6:.1f} MB) from {len(patch.layers)} layers of "
            f"{len(traversals)} traversals in {elapsed * 1e3:.1f} ms; excluded: "
            f"{', '.join(patch.excluded_traversal_ids) or 'none'}"
        )
    return 0


def _catalog(args: argparse.Namespace) -> int:
    from priormap_client import MapTileClient

    with MapTileClient(args.maptile, token=args.token, timeout_s=args.timeout) as client:
        rows = client.list_traversals(args.city)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "traversal_id": t.meta.traversal_id,
                        "log_id": t.meta.log_id,
                        "city": t.meta.city,
                        "start_time_ns": t.meta.start_time_ns,
                        "end_time_ns": t.meta.end_time_ns,
                        "tiles": len(t.tiles),
                        "points": t.point_count,
                        "status": t.status,
                    }
                    for t in rows
                ]
            )
        )
        return 0
    print(f"{'traversal':<40} {'log':<38} {'city':<5} {'tiles':>5} {'points':>10} status")
    for t in rows:
        print(
            f"{t.meta.traversal_id:<40} {t.meta.log_id:<38} {t.meta.city:<5} {len(t.tiles):>5} "
            f"{t.point_count:>10} {t.status}"
        )
    print(f"{len(rows)} traversals")
    return 0


def _coverage(args: argparse.Namespace) -> int:
    from priormap_client import MapTileClient

    with MapTileClient(args.maptile, token=args.token, timeout_s=args.timeout) as client:
        rows = client.coverage(args.city)
    if args.json:
        print(
            json.dumps(
                [
                    {"tx": r.key.tx, "ty": r.key.ty, "traversals": r.traversal_count, "points": r.point_count}
                    for r in rows
                ]
            )
        )
        return 0
    for r in rows:
        print(f"tile ({r.key.tx:>4}, {r.key.ty:>4}): {r.traversal_count} traversals, {r.point_count} points")
    return 0


def _export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from priormap.errors import InvalidArgument
    from priormap.mapformat import TileKey, validate_city
    from priormap_apps.export import Region, check_cell, export_map
    from priormap_client import MapTileClient

    validate_city(args.city)
    check_cell(args.cell)
    region = Region(*args.region) if args.region else None
    wanted = set(parse_tiles(args.city, args.tile))
    with MapTileClient(args.maptile, token=args.token, timeout_s=args.timeout) as client:
        stored = {TileKey(args.city, r.key.tx, r.key.ty) for r in client.coverage(args.city)}
        tiles = stored if not wanted else stored & wanted
        if region is not None:
            tiles &= set(region.tiles(args.city))
        if not tiles:
            raise InvalidArgument("tile", f"no stored tile of {args.city} in the selection")
        summary = export_map(
            client,
            args.city,
            sorted(tiles),
            Path(args.out),
            args.fmt,
            region=region,
            voxel_m=args.voxel,
            cell_m=args.cell,
        )
    if args.json:
        print(
            json.dumps(
                {"files": [str(p) for p in summary.files], "points": summary.points, "tiles": summary.tiles}
            )
        )
    else:
        print(
            f"{summary.points} points of {summary.tiles} tiles in {len(summary.files)} files under {args.out}"
        )
    return 0
