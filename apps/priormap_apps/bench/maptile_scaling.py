"""The scaling study of `priormap bench maptile --traversals N1 N2 ...`: patch cost vs traversals per tile.

One store grows through the counts (every drive revisits the same synthetic scene of each tile,
`synthetic_revisit`), and at each count patch time (cold and warm), bytes, points, the query-time 0.2 m
merge and the catalog load are measured over the traversal layers, then the store is compacted
(incrementally after the first count) and measured again.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap_apps.bench.maptile_common import latency_stats, log, print_report, random_poses, synthetic_tiles


def run_scaling(args: argparse.Namespace) -> int:
    """Patch cost vs traversals per tile, with and without compaction, on one growing store."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore
    from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene

    counts = sorted(set(args.traversals))
    root = Path(args.workdir) / "scaling"
    shutil.rmtree(root, ignore_errors=True)  # compaction changes the store: always start afresh
    store_path = root / "map.zarr"
    tiles = synthetic_tiles(args)
    seen_fraction = 0.8
    scenes = {t: synthetic_scene(t, round(args.points / seen_fraction), args.descriptor_dim) for t in tiles}
    poses = random_poses(args, args.queries, seed=1)
    writer = MapTileService(MapStore(str(store_path), descriptor_dim=args.descriptor_dim), cache_bytes=0)
    rows: list[dict[str, Any]] = []
    written = 0
    try:
        for count in counts:
            start = time.perf_counter()
            while written < count:
                meta, layers = synthetic_revisit(written, scenes, seen_fraction=seen_fraction)
                session = writer.begin_traversal(meta)
                ids = [writer.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
                writer.commit_traversal(session, ids)
                written += 1
            log(f"{count} traversals per tile written ({time.perf_counter() - start:.1f} s)")
            row: dict[str, Any] = {"traversals": count}
            row["without"] = _measure_scaling(args, store_path, poses, use_merged=False)
            start = time.perf_counter()
            results = writer.compact(min_new_layers=1)
            row["compaction"] = {
                "seconds": time.perf_counter() - start,
                "tiles": len(results),
                "incremental": all(r.action == "incremental" for r in results),
                "voxels_per_tile": statistics.median(r.voxel_count for r in results),
            }
            row["with"] = _measure_scaling(args, store_path, poses, use_merged=True)
            log(
                f"{count}: warm {row['without']['warm']['p50_ms']:.1f} -> "
                f"{row['with']['warm']['p50_ms']:.1f} ms, cold {row['without']['cold']['p50_ms']:.1f} -> "
                f"{row['with']['cold']['p50_ms']:.1f} ms"
            )
            rows.append(row)
    finally:
        writer.close()
    ratios = _scaling_ratios(rows)
    result: dict[str, Any] = {
        "map": {
            "tiles": len(tiles),
            "points_per_layer": args.points,
            "descriptor_dim": args.descriptor_dim,
            "range_m": args.range_m,
            "queries": args.queries,
            "scene": f"each drive sees {seen_fraction:.0%} of a fixed scene per tile",
        },
        "rows": rows,
        "ratios": ratios,
    }
    result["goals"] = {
        "compacted_cold_within_1.5x": ratios["with"]["cold_p50"] <= 1.5,
        "compacted_warm_within_1.5x": ratios["with"]["warm_p50"] <= 1.5,
    }
    return print_report(result, _scaling_table(result), args.out)


def _measure_scaling(
    args: argparse.Namespace, store_path: Path, poses: list[SE3], *, use_merged: bool
) -> dict[str, Any]:
    """Catalog load, cold and warm patches, and the 0.2 m merge, of one service over the store."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    def open_service() -> MapTileService:
        return MapTileService(
            MapStore(str(store_path), create=False), cache_bytes=8 << 30, use_merged_layers=use_merged
        )

    loads = []
    for _ in range(3):
        start = time.perf_counter()
        service = open_service()  # lists and parses every manifest
        loads.append(time.perf_counter() - start)
        service.close()
    service = open_service()
    try:

        def query(pose: SE3, merge_voxel_m: float = 0.0) -> PatchQuery:
            return service.make_query(
                city="SYN", city_T_ego=pose, range_m=args.range_m, merge_voxel_m=merge_voxel_m
            )

        service.get_patch(query(poses[0]))  # start the reader threads
        cold, warm, sizes, points = [], [], [], []
        for pose in poses:
            service.cache.clear()
            start = time.perf_counter()
            patch = service.get_patch(query(pose))
            cold.append(time.perf_counter() - start)
            sizes.append(patch.nbytes)
            points.append(patch.point_count)
        for pose in poses:
            start = time.perf_counter()
            service.get_patch(query(pose))
            warm.append(time.perf_counter() - start)
        merged = []
        for pose in poses[: max(1, args.merge_queries)]:
            start = time.perf_counter()
            service.get_patch(query(pose, 0.2))
            merged.append(time.perf_counter() - start)
    finally:
        service.close()
    return {
        "catalog_load_ms": statistics.median(loads) * 1e3,
        "cold": latency_stats(cold),
        "warm": latency_stats(warm),
        "merge_0.2m_warm": latency_stats(merged),
        "bytes_per_patch": int(statistics.median(sizes)),
        "points_per_patch": int(statistics.median(points)),
    }


def _scaling_ratios(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Each figure at the most traversals over the same figure at the fewest."""
    first, last = rows[0], rows[-1]
    out = {}
    for mode in ("without", "with"):
        a, b = first[mode], last[mode]
        out[mode] = {
            "cold_p50": b["cold"]["p50_ms"] / a["cold"]["p50_ms"],
            "warm_p50": b["warm"]["p50_ms"] / a["warm"]["p50_ms"],
            "merge_0.2m_p50": b["merge_0.2m_warm"]["p50_ms"] / a["merge_0.2m_warm"]["p50_ms"],
            "bytes": b["bytes_per_patch"] / a["bytes_per_patch"],
            "points": b["points_per_patch"] / a["points_per_patch"],
            "catalog_load": b["catalog_load_ms"] / a["catalog_load_ms"],
        }
    return out


def _scaling_table(result: dict[str, Any]) -> str:
    header = (
        f"{'traversals':>10} {'mode':<8} {'cold ms':>8} {'warm ms':>8} {'merge ms':>9} "
        f"{'MB':>7} {'points':>9} {'catalog ms':>10}"
    )
    lines = [header, "-" * len(header)]
    for row in result["rows"]:
        for mode in ("without", "with"):
            m = row[mode]
            lines.append(
                f"{row['traversals']:>10} {mode:<8} {m['cold']['p50_ms']:>8.1f} {m['warm']['p50_ms']:>8.1f} "
                f"{m['merge_0.2m_warm']['p50_ms']:>9.1f} {m['bytes_per_patch'] / 1e6:>7.1f} "
                f"{m['points_per_patch']:>9} {m['catalog_load_ms']:>10.1f}"
            )
        c = row["compaction"]
        lines.append(
            f"{'':>10} compaction of {c['tiles']} tiles: {c['seconds']:.1f} s "
            f"({'incremental' if c['incremental'] else 'from the layers'}), "
            f"{c['voxels_per_tile']:.0f} voxels per tile"
        )
    rows = result["rows"]
    lines.append(f"ratios {rows[-1]['traversals']} / {rows[0]['traversals']} traversals per tile:")
    for mode, r in result["ratios"].items():
        lines.append(
            f"  {mode:<8} cold {r['cold_p50']:.2f}x, warm {r['warm_p50']:.2f}x, "
            f"merge {r['merge_0.2m_p50']:.2f}x, bytes {r['bytes']:.2f}x, points {r['points']:.2f}x, "
            f"catalog load {r['catalog_load']:.2f}x"
        )
    lines.append("goals: " + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in result["goals"].items()))
    return "\n".join(lines)
