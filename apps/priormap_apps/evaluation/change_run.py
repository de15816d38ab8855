"""`priormap eval-changes`: ingest a world's logs in time order into a fresh map, then score its changes.

Every log goes the production way: the map builder builds it, compares it with the prior it reads from a
real map-tile process over gRPC, and commits its layers with the changes it found. The changes are then
read back from the map-tile service's REST API (`GET /v1/changes`) and scored against `world.json`
(`evaluation/changes.py`). Outputs: `changes.json` (figures), `changes.md` (tables), `changes.png`.

With `compact_every` = k, every k-th log is followed by a tile compaction of the store (as `priormap
compact` beside a running service), so the next drives compare against each tile's merged voxels and
the layers since, not every earlier drive's layers, as in a fleet's map.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pickle
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from priormap.changes import CELLS_PER_TILE, CHANGE_CELL_M, KIND_NAMES, TileChange, TraversalChanges
from priormap.errors import FailedPrecondition, InvalidArgument
from priormap.mapformat import TileKey
from priormap.processes import ServiceProcess, free_port
from priormap_apps.evaluation.changes import ChangeTruth, plot_changes, score_changes
from priormap_mapbuilder import BUILDER_VERSION
from priormap_mapbuilder.builder import (
    BuilderEnvironment,
    IngestOptions,
    LayerWriter,
    build_drive,
    open_drive,
)
from priormap_mapbuilder.changes import ChangeConfig
from priormap_mapbuilder.pipeline import BuiltTraversal
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig
from priormap_maptile.compactor import CompactionResult

NEAR_M = 25.0  # a log "drives near" a change when a camera passed within this of the region
CATALOG_REFRESH_S = 0.5  # the map-tile process's catalog reload period in a run that compacts


def _log_dirs(world: Path) -> list[Path]:
    return sorted(
        p for split in ("train", "val") if (world / split).is_dir() for p in (world / split).iterdir()
    )


def _near_changes(built: BuiltTraversal, truths: list[ChangeTruth]) -> list[str]:
    """The changes whose region a camera of the drive came within NEAR_M of."""
    centres = np.stack([v.cam_T_city.inverse().translation[:2] for v in built.views]) if built.views else None
    if centres is None:
        return []
    out = []
    for truth in truths:
        lo, hi = truth.region_xy_m.min(axis=0), truth.region_xy_m.max(axis=0)
        gap = np.maximum(np.maximum(lo - centres, centres - hi), 0.0)
        if float(np.min(np.linalg.norm(gap, axis=1))) <= NEAR_M:
            out.append(truth.change_id)
    return out


def fetch_changes(http_base: str, city: str, confirmed: bool = False) -> list[TraversalChanges]:
    """Every committed change of a city, read back through the service's REST API (`GET /v1/changes`).

    With `confirmed`, only the cells a later drive confirmed, each as a change of the confirming drive
    observed when it confirmed them: scored like the flags, its latency counts to the confirmation.
    """
    url = f"{http_base}/v1/changes?city={city}&since=0&max_cells={CELLS_PER_TILE**2}"
    with urllib.request.urlopen(url + ("&confirmed=true" if confirmed else ""), timeout=60) as response:
        items = json.load(response)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for item in items:
        if item["truncated"]:
            raise FailedPrecondition("changes", f"tile {item['tx']},{item['ty']}: cells were left out")
        by = item["confirmed_by"] if confirmed else item["traversal_id"]
        groups.setdefault((by, item["traversal_id"]), []).append(item)
    return [_doc_of(city, by, entries, confirmed) for (by, _), entries in groups.items()]


def _doc_of(city: str, traversal_id: str, entries: list[dict[str, Any]], confirmed: bool) -> TraversalChanges:
    """One traversal's REST items as a changes document (cells and kinds only)."""
    bits = {name: bit for bit, name in KIND_NAMES.items()}
    tiles = tuple(
        TileChange(
            TileKey(city, e["tx"], e["ty"]),
            np.floor(np.asarray(e["cells_m"], np.float64).reshape(-1, 2) / CHANGE_CELL_M + 0.5).astype(
                np.int64
            ),
            np.array([sum(bits[k] for k in ks) for ks in e["cell_kinds"]], np.uint8),
        )
        for e in entries
    )
    observed = entries[0]["confirmed_time_ns" if confirmed else "observed_time_ns"]
    return TraversalChanges(traversal_id, city, observed, tiles)


def run_change_eval(
    world: Path,
    out: Path,
    options: IngestOptions,
    planes: int = 32,
    say: Callable[[str], None] = print,
    compact_every: int = 0,
    build_cache: Path | None = None,
    detector: ChangeConfig | None = None,
) -> dict[str, Any]:
    """Ingest every log of `world` in time order through a real map-tile process; score; write the report.

    `compact_every` > 0 compacts the store after every that many logs (0: never); `build_cache` keeps
    and reuses each drive's build (see the module docstring); `detector` sets the change
    detector's thresholds (default: the builder's).
    """
    if compact_every < 0:
        raise InvalidArgument("compact_every", f"must be >= 0, got {compact_every}")
    description = json.loads((world / "world.json").read_text())
    truths = [ChangeTruth.from_json(e) for e in description.get("changes", [])]
    if not truths:
        raise FailedPrecondition(
            "world", "world.json lists no changes; generate it with `priormap world --changes`"
        )
    city = str(description.get("city_name", "SYN"))
    if (out / "map.zarr").exists():
        raise FailedPrecondition("out", f"{out} holds a map from an earlier run; choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    env = BuilderEnvironment(
        data_roots=(world,), pca_dir=out / "pca", planesweep=PlaneSweepConfig(num_planes=planes)
    )
    logs = sorted(_log_dirs(world), key=lambda p: open_drive(p, options, env).time_span_ns[0])
    grpc_port, http_port = free_port(), free_port()
    args = ["serve", "maptile", "--store", str(out / "map.zarr"), "--grpc-port", str(grpc_port)]
    args += ["--http-port", str(http_port), "--no-zenoh"]
    refresh = {"PRIORMAP_MAPTILE_REFRESH_INTERVAL_S": str(CATALOG_REFRESH_S)} if compact_every else None
    service = ServiceProcess("maptile", args, out / "maptile.log", refresh)
    target, http_base = f"127.0.0.1:{grpc_port}", f"http://127.0.0.1:{http_port}"
    near: dict[str, list[str]] = {t.change_id: [] for t in truths}
    log_times: dict[str, int] = {}
    try:
        service.wait_healthy(target)
        writer = LayerWriter(target, change_config=detector)
        for i, log in enumerate(logs):
            t0 = time.monotonic()
            built, cached = _build(log, options, env, planes, build_cache)
            log_times[built.meta.log_id] = built.meta.start_time_ns
            for change_id in _near_changes(built, truths):
                near[change_id].append(built.meta.log_id)
            t1 = time.monotonic()
            summary = writer.write(built)
            found = summary["changes"] or {"tiles": []}
            t2 = time.monotonic()
            compacted = ""
            if compact_every and (i + 1) % compact_every == 0:
                done = compact_store(out / "map.zarr", city)
                await_merged(http_base, done)
                compacted = f", {len(done)} tiles compacted in {time.monotonic() - t2:.0f} s"
            build_s = f"{t1 - t0:.0f} s{' (cached)' if cached else ''}"
            say(
                f"[eval-changes] log {i + 1}/{len(logs)} {log.name}: {len(found['tiles'])} tiles changed"
                f"{compacted} ({time.monotonic() - t0:.0f} s: {_parts_line(build_s, summary)})"
            )
        docs = fetch_changes(http_base, city)
        confirmed = fetch_changes(http_base, city, confirmed=True)
    finally:
        service.stop()
    settings = {
        "reconstruction": options.reconstruction,
        "features": options.features,
        "frame_stride": options.frame_stride,
        "logs": len(logs),
        "compact_every": compact_every,
        "detector": dataclasses.asdict(detector or ChangeConfig()),
    }
    return _write_report(out, truths, (docs, confirmed), (near, log_times), settings)


def _write_report(
    out: Path,
    truths: list[ChangeTruth],
    found: tuple[list[TraversalChanges], list[TraversalChanges]],
    drives: tuple[dict[str, list[str]], dict[str, int]],
    settings: dict[str, Any],
) -> dict[str, Any]:
    """Score the flags and their confirmed part; write `changes.json`, `changes.md` and the pictures."""
    (docs, confirmed), (near, log_times) = found, drives
    figures = score_changes(truths, docs, near, log_times)
    figures["confirmed"] = score_changes(truths, confirmed, near, log_times)
    figures["settings"] = settings
    (out / "changes.json").write_text(json.dumps(figures, indent=2))
    (out / "changes.md").write_text(
        report_markdown(figures)
        + "\n## Confirmed by a later drive\n\n"
        + report_markdown(figures["confirmed"])
    )
    plot_changes(truths, docs, out / "changes.png")
    plot_changes(truths, confirmed, out / "changes-confirmed.png")
    return figures


def _parts_line(build: str, summary: dict[str, Any]) -> str:
    """Where a drive's time went: its build, and the writer's prior read, compare and write."""
    parts = summary["seconds"]
    return (
        f"build {build}, prior read {parts['prior']:.1f} s ({summary['prior_points'] / 1e6:.2f} M points), "
        f"compare {parts['compare']:.1f} s, judge {parts['judge']:.1f} s, write {parts['commit']:.1f} s"
    )


def _build(
    log: Path, options: IngestOptions, env: BuilderEnvironment, planes: int, cache: Path | None
) -> tuple[BuiltTraversal, bool]:
    """The drive's build, and whether it came from `cache` (a build by the same world, options, builder)."""
    if cache is None:
        return build_drive(log, options, env), False
    key = {
        "world": hashlib.sha256((log.parent.parent / "world.json").read_bytes()).hexdigest(),
        "log": log.name,
        "options": options.to_json(),
        "planes": planes,
        "builder": BUILDER_VERSION,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    path = cache / f"{log.name}-{digest}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes()), True  # a cache this command wrote
    built = build_drive(log, options, env)
    cache.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    partial.write_bytes(pickle.dumps(built, protocol=pickle.HIGHEST_PROTOCOL))
    partial.replace(path)
    return built, False


def compact_store(store: Path, city: str) -> list[CompactionResult]:
    """Merge every tile's uncovered layers into its merged layer, on the store beside the running service."""
    from priormap_maptile.main import open_store
    from priormap_maptile.service import MapTileService
    from priormap_maptile.settings import load_settings

    settings = load_settings(store=str(store))
    service = MapTileService(open_store(settings, create=False), cache_bytes=0, read_threads=1)
    try:
        return service.compact(city, min_new_layers=1)
    finally:
        service.close()


def await_merged(http_base: str, results: list[CompactionResult], timeout_s: float = 120.0) -> None:
    """Wait until the service reads each compacted tile's new merged layer (its catalog reloads on a period).

    Raises:
        FailedPrecondition: a tile's merged layer did not appear within `timeout_s`.
    """
    deadline = time.monotonic() + timeout_s
    for result in results:
        if result.action == "withdrawn":
            continue
        tile = result.tile
        while True:
            with urllib.request.urlopen(
                f"{http_base}/v1/tiles/{tile.city}/{tile.tx}/{tile.ty}", timeout=30
            ) as r:
                merged = json.load(r)["merged"]
            if merged is not None and len(merged["covered_traversal_ids"]) == result.traversal_count:
                break
            if time.monotonic() > deadline:
                raise FailedPrecondition("compaction", f"tile {tile.tx},{tile.ty}: merged layer not served")
            time.sleep(0.05)


def report_markdown(figures: dict[str, Any]) -> str:
    """The figures as tables."""
    lines = [
        "| kind | changes | detectable | flagged | area recall | right kind | median latency (logs / h) |"
    ]
    lines.append("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for kind, k in figures["kinds"].items():
        latency = (
            f"{k['median_latency_logs']} / {k['median_latency_h']}"
            if k["median_latency_logs"] is not None
            else "—"
        )
        lines.append(
            f"| {kind} | {k['changes']} | {k['detectable']} | {k['flagged']} | {k['area_recall']} "
            f"| {k['area_recall_right_kind']} | {latency} |"
        )
    t = figures["tiles"]
    lines += [
        "",
        f"Tiles: {t['flagged']} flagged, {t['expected']} expected; "
        f"precision {t['precision']}, recall {t['recall']}.",
    ]
    lines.append(
        f"Area: {figures['flagged_area_m2']:.1f} m² flagged, "
        f"{figures['false_area_m2']:.1f} m² of it outside every change "
        f"(area precision {figures['area_precision']}); of the false area, "
        + ", ".join(f"{k} {v:.1f} m²" for k, v in figures["false_area_by_kind_m2"].items())
        + "."
    )
    lines += ["", "| change | kind | detectable at | flagged area (m²) |", "| --- | --- | --- | ---: |"]
    lines += [
        f"| {c['change_id']} | {c['kind']} | {c['detectable_at'] or '—'} | {c['flagged_area_m2']:.1f} |"
        for c in figures["changes"]
    ]
    return "\n".join(lines) + "\n"
