"""Prior stores of an ablation: each train log built by the map builder, committed into one store per variant.

Stores hold the **train logs only**: a held-out (val) log's prior comes from the train logs, and a train
log's prior during training from the other train logs (the service's exclusion of the current log and of
traversals within 120 s). Stores that share a reconstruction backend reuse each chunk's reconstruction, so
the geometry-only and the semantic store hold the same points and differ only in their descriptors.

Layers are written through the service object's write API (begin, put, commit), the same calls the gRPC
servicer makes; a log already committed to a store is skipped, so an interrupted build resumes. Stores
built with other settings (another builder version, another sweep; `stores/stores.json`) are refused
rather than completed with different points.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from priormap.data.av2_reader import AV2Reader
from priormap_apps.ablation.config import AblationConfig, StoreSpec
from priormap_apps.ablation.records import claim_directory
from priormap_mapbuilder import BUILDER_VERSION
from priormap_mapbuilder.builder import (
    BuilderEnvironment,
    IngestOptions,
    make_feature_backend,
    make_reconstruction,
    open_drive,
)
from priormap_mapbuilder.drive import Chunk
from priormap_mapbuilder.pca import PcaStore
from priormap_mapbuilder.pipeline import BuiltTraversal, TraversalBuilder
from priormap_mapbuilder.reconstruction.base import Reconstruction, ReconstructionBackend
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig


class MemoReconstruction:
    """A reconstruction backend that remembers each chunk's result (keyed by its views' camera and time)."""

    def __init__(self, backend: ReconstructionBackend) -> None:
        self.backend = backend
        self.name = backend.name
        self._memo: dict[tuple[object, ...], Reconstruction] = {}

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        """The wrapped backend's result, computed once per chunk."""
        key = tuple((v.camera, v.timestamp_ns) for v in chunk.views)
        if key not in self._memo:
            self._memo[key] = self.backend.reconstruct(chunk)
        return self._memo[key]

    def clear(self) -> None:
        """Forget every chunk (call between drives)."""
        self._memo.clear()


@dataclass(frozen=True)
class StoreBuildRecord:
    """What building one (store, log) did."""

    store: str
    log_id: str
    layers: int
    points: int
    seconds: float


def store_dir(stores: Path, name: str) -> Path:
    """`<stores>/<name>` (by default `stores` is `OUT/stores`)."""
    return stores / name


def write_traversal(service: Any, built: BuiltTraversal) -> None:
    """Begin, put every layer, commit (abort on failure): the map-tile service's write protocol."""
    session = service.begin_traversal(built.meta)
    try:
        ids = [
            service.put_layer(session, tile, points).layer_id for tile, points in sorted(built.layers.items())
        ]
        service.commit_traversal(session, ids)
    except BaseException:
        service.abort_traversal(session)
        raise


def claim_stores(config: AblationConfig, stores: Path) -> None:
    """Record the build settings in `stores/stores.json`, or check that existing stores were built with them.

    Completing a store with other plane-sweep settings (or another builder) would mix two maps in one.

    Raises:
        FailedPrecondition: the stores were built with other settings, or hold stores without a record.
    """
    wanted = {"builder_version": BUILDER_VERSION, **config.store_settings()}
    claim_directory(stores, "stores.json", wanted, "stores", "use another --stores")


def build_stores(
    config: AblationConfig, world: Path, stores: Path, say: Callable[[str], None] = print
) -> list[StoreBuildRecord]:
    """Build every store the rows read from the world's train logs (skipping logs already committed).

    Stores live under `stores/`, PCA bases beside it in `stores/../pca`.

    Returns:
        One record per (store, log) built in this call.
    """
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    specs = config.store_specs
    if not specs:
        return []
    train_logs = AV2Reader(world, "train").log_ids()
    env = BuilderEnvironment(
        pca_dir=stores.parent / "pca",
        dinov3_weights=config.dinov3_weights,
        planesweep=PlaneSweepConfig(
            num_planes=config.planes,
            temporal_offsets=config.sweep_offsets,
            cross_camera=config.sweep_cross_camera,
        ),
    )
    claim_stores(config, stores)
    services = {s.name: MapTileService(MapStore(str(store_dir(stores, s.name)), create=True)) for s in specs}
    records: list[StoreBuildRecord] = []
    memos: dict[str, MemoReconstruction] = {}
    try:
        for i, log_id in enumerate(train_logs):
            for spec in specs:
                service = services[spec.name]
                if any(m.meta.log_id == log_id for m in service.list_traversals()):
                    continue
                memo = memos.get(spec.reconstruction)
                if memo is None:
                    options = IngestOptions(reconstruction=spec.reconstruction)
                    memo = memos[spec.reconstruction] = MemoReconstruction(make_reconstruction(options, env))
                started = time.perf_counter()
                built = _build(spec, world / "train" / log_id, config, env, memo)
                write_traversal(service, built)
                seconds = time.perf_counter() - started
                points = sum(p.point_count for p in built.layers.values())
                records.append(StoreBuildRecord(spec.name, log_id, len(built.layers), points, seconds))
                say(
                    f"store {spec.name}: log {i + 1}/{len(train_logs)} {log_id[:8]} "
                    f"({spec.reconstruction} + {spec.features}): {len(built.layers)} layers, "
                    f"{points} points, {seconds:.1f} s"
                )
            for memo in memos.values():
                memo.clear()
    finally:
        for service in services.values():
            service.close()
    return records


def _build(
    spec: StoreSpec, log_dir: Path, config: AblationConfig, env: BuilderEnvironment, memo: MemoReconstruction
) -> BuiltTraversal:
    options = IngestOptions(
        reconstruction=spec.reconstruction, features=spec.features, frame_stride=config.ingest_frame_stride
    )
    drive = open_drive(log_dir, options, env)
    features = make_feature_backend(options, env)
    builder = TraversalBuilder(memo, features, env.build, PcaStore(env.pca_dir), options.pca_version)
    return builder.build(drive)
