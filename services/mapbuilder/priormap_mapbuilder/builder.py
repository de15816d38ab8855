"""One ingest, end to end: open the drive, build its layers, write and commit them through the map-tile gRPC.

The drive's path is confined to the data roots first. Shared by `priormap ingest` and the worker.

The traversal id is the log id, so re-ingesting a drive replaces its layers (one atomic commit) and a drive
is never in the map twice. Nothing is written before every chunk has been processed; a failure while
writing aborts the session, so a failed ingest leaves the map as it was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from priormap.changes import KIND_NAMES, TraversalChanges
from priormap.data import RING_CAMERAS
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap.geometry import SE3
from priormap.mapformat import TileKey, TraversalMeta
from priormap.transport import ClientTls
from priormap.wire import tile_records_from_header
from priormap_client.errors import ServiceUnavailable
from priormap_mapbuilder.backends import FEATURE_BACKENDS, RECONSTRUCTION_BACKENDS, make_features
from priormap_mapbuilder.backends import make_reconstruction as make_backend
from priormap_mapbuilder.changes import ChangeConfig, PriorPoints, detect_changes, merge_layers
from priormap_mapbuilder.confirmation import earlier_records, judge_records
from priormap_mapbuilder.drive import Drive, DriveConfig, resolve_log_dir
from priormap_mapbuilder.features.base import FeatureBackend
from priormap_mapbuilder.pca import PcaStore
from priormap_mapbuilder.pipeline import BuildConfig, BuiltTraversal, StageCounts, TraversalBuilder
from priormap_mapbuilder.reconstruction.base import ReconstructionBackend
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig

if TYPE_CHECKING:
    from priormap_client.maptile import MapTileClient

log = logging.getLogger(__name__)

# What change detection reads of the prior: where, its colour, and how many drives each voxel stands for.
PRIOR_COLUMNS = ("xyz_city", "rgb", "traversal_count")


@dataclass(frozen=True)
class IngestOptions:
    """What a caller chooses per drive (a job request carries these).

    Attributes:
        reconstruction: `planesweep` (default, weight-free), `pi3x` (needs the `pi3` package and weights) or
            `oracle` (synthetic ground truth; an upper bound, labelled in the traversal metadata).
        features: `none`, `oracle-semantic` (synthetic classes; an upper bound) or `dinov3`.
        cameras: cameras used.
        frames_per_chunk: synchronized timestamps per chunk.
        frame_stride: every n-th timestamp.
        max_frames: at most this many timestamps (0: all).
        oracle_noise_rel: depth noise of the oracle backend.
        pca_version: use this stored basis (empty: the feature backend's current one, fitted if none).
    """

    reconstruction: str = "planesweep"
    features: str = "none"
    cameras: tuple[str, ...] = RING_CAMERAS
    frames_per_chunk: int = 12
    frame_stride: int = 1
    max_frames: int = 0
    oracle_noise_rel: float = 0.0
    pca_version: str = ""

    def __post_init__(self) -> None:
        if self.reconstruction not in RECONSTRUCTION_BACKENDS:
            raise InvalidArgument(
                "backend", f"{self.reconstruction!r} is not one of {', '.join(RECONSTRUCTION_BACKENDS)}"
            )
        if self.features not in FEATURE_BACKENDS:
            raise InvalidArgument(
                "features", f"{self.features!r} is not one of {', '.join(FEATURE_BACKENDS)}"
            )
        DriveConfig(self.cameras, self.frames_per_chunk, self.frame_stride, self.max_frames)

    def to_json(self) -> dict[str, Any]:
        """JSON form (job files)."""
        return {
            "reconstruction": self.reconstruction,
            "features": self.features,
            "cameras": list(self.cameras),
            "frames_per_chunk": self.frames_per_chunk,
            "frame_stride": self.frame_stride,
            "max_frames": self.max_frames,
            "oracle_noise_rel": self.oracle_noise_rel,
            "pca_version": self.pca_version,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> IngestOptions:
        """Inverse of `to_json`; also parses options that arrive as JSON (a Zenoh submission).

        Raises:
            InvalidArgument: an unknown option, or a value of the wrong type, naming the option.
        """
        for name, value in data.items():
            _check_option(name, value)
        return cls(**{**data, "cameras": tuple(data.get("cameras", RING_CAMERAS))})


# The JSON type of each option (bool is refused where a number is expected).
_OPTION_TYPES: dict[str, tuple[type, ...]] = {
    "reconstruction": (str,),
    "features": (str,),
    "cameras": (list, tuple),
    "frames_per_chunk": (int,),
    "frame_stride": (int,),
    "max_frames": (int,),
    "oracle_noise_rel": (int, float),
    "pca_version": (str,),
}


def _check_option(name: str, value: Any) -> None:
    """Refuse an option that `IngestOptions` does not have, or a value of the wrong JSON type."""
    kinds = _OPTION_TYPES.get(name)
    if kinds is None:
        raise InvalidArgument(name, f"unknown option (known: {', '.join(_OPTION_TYPES)})")
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise InvalidArgument(name, f"expected {' or '.join(k.__name__ for k in kinds)}, got {value!r}")
    if name == "cameras" and not all(isinstance(c, str) for c in cast(Sequence[Any], value)):
        raise InvalidArgument(name, "expected a list of camera names")
    if name == "oracle_noise_rel" and not 0 <= float(cast(float, value)) <= 1:
        raise InvalidArgument(name, f"{value} is outside [0, 1]")


@dataclass(frozen=True)
class BuilderEnvironment:
    """Deployment facts an ingest needs (from the worker's settings or the CLI).

    Attributes:
        data_roots: drives must lie under one of these (empty: anywhere; the worker always sets them).
        cities: accepted city codes (empty: any valid code).
        pca_dir: directory of PCA bases.
        pi3x_weights: local Pi3X weights (`model.safetensors` or its directory).
        dinov3_weights: local DINOv3 weights directory (Hugging Face layout).
        device: torch device of model backends.
        build: filters and pooling.
        planesweep: plane-sweep parameters.
    """

    data_roots: tuple[Path, ...] = ()
    cities: tuple[str, ...] = ()
    pca_dir: Path = Path("data/pca")
    pi3x_weights: Path | None = None
    dinov3_weights: Path | None = None
    device: str = "cpu"
    build: BuildConfig = field(default_factory=BuildConfig)
    planesweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)


def make_reconstruction(options: IngestOptions, env: BuilderEnvironment) -> ReconstructionBackend:
    """The reconstruction backend an ingest asks for, with the deployment's weights and device."""
    return make_backend(
        options.reconstruction,
        device=env.device,
        pi3x_weights=env.pi3x_weights,
        planesweep=env.planesweep,
        oracle_noise_rel=options.oracle_noise_rel,
    )


def make_feature_backend(options: IngestOptions, env: BuilderEnvironment) -> FeatureBackend:
    """The feature backend an ingest asks for, with the deployment's weights and device."""
    return make_features(options.features, device=env.device, dinov3_weights=env.dinov3_weights)


def open_drive(log_dir: Path | str, options: IngestOptions, env: BuilderEnvironment) -> Drive:
    """Confine the path to the data roots and open the drive (validates cameras, images, poses, city)."""
    real = resolve_log_dir(log_dir, env.data_roots)
    config = DriveConfig(options.cameras, options.frames_per_chunk, options.frame_stride, options.max_frames)
    return Drive(real, config, env.cities)


def build_drive(
    log_dir: Path | str,
    options: IngestOptions,
    env: BuilderEnvironment,
    progress: Callable[[int, int, StageCounts], None] | None = None,
) -> BuiltTraversal:
    """Build a drive's layers (writes nothing but a newly fitted PCA basis)."""
    drive = open_drive(log_dir, options, env)
    features = make_feature_backend(options, env)
    builder = TraversalBuilder(
        make_reconstruction(options, env), features, env.build, PcaStore(env.pca_dir), options.pca_version
    )
    built = builder.build(drive, progress)
    if not built.layers:
        raise FailedPrecondition(
            "log_dir", f"{drive.log_id}: no point survived the filters; nothing to write"
        )
    return built


class LayerWriter:
    """Writes a built traversal through the map-tile gRPC API (the SDK), all or nothing.

    Before writing, the traversal is compared with the prior of its tiles (`changes.py`) and what it
    found changed is committed with its layers.
    """

    def __init__(
        self,
        target: str,
        token: str = "",
        timeout_s: float = 120.0,
        tls: ClientTls | None = None,
        change_config: ChangeConfig | None = None,
        detect: bool = True,
    ) -> None:
        self.target = target
        self.token = token
        self.timeout_s = timeout_s
        self.tls = tls
        self.change_config = change_config or ChangeConfig()
        self.detect = detect

    def write(self, built: BuiltTraversal, cancelled: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Detect changes, begin, put every layer, commit (abort on failure or cancellation).

        Returns the commit summary, with the changed tiles.
        """
        from priormap_client.maptile import MapTileClient

        seconds = {"prior": 0.0, "compare": 0.0, "judge": 0.0}
        prior_points = 0
        with MapTileClient(self.target, token=self.token, timeout_s=self.timeout_s, tls=self.tls) as client:
            changes = None
            if self.detect and built.views:
                started = time.monotonic()
                prior = fetch_prior(client, built.meta, built.layers)
                prior_points = len(prior.xyz_city)
                seconds["prior"] = time.monotonic() - started
                changes = detect_changes(built.meta, prior, built.layers, built.views, self.change_config)
                seconds["compare"] = time.monotonic() - started - seconds["prior"]
                changes = self._with_verdicts(client, changes, prior, built)
                seconds["judge"] = time.monotonic() - started - seconds["prior"] - seconds["compare"]
            started = time.monotonic()
            session = client.begin_traversal(built.meta)
            try:
                ids: list[str] = []
                for tile, points in sorted(built.layers.items()):
                    if cancelled is not None and cancelled():
                        raise FailedPrecondition("job", "cancelled before commit")
                    ids.append(client.put_layer(session, tile, points))
                info = client.commit_traversal(session, ids, changes=changes)
            except BaseException:
                with contextlib.suppress(Exception):  # the service expires abandoned sessions anyway
                    client.abort_traversal(session)
                raise
        return {
            "traversal_id": info.meta.traversal_id,
            "version": info.version,
            "point_count": int(info.point_count),
            "tiles": len(info.tiles),
            "changes": None if changes is None else change_summary(changes),
            "prior_points": prior_points,
            "seconds": {**seconds, "commit": time.monotonic() - started},
        }

    def _with_verdicts(
        self, client: MapTileClient, changes: TraversalChanges, prior: PriorPoints, built: BuiltTraversal
    ) -> TraversalChanges:
        """`changes` with the drive's verdicts on the earlier change records of its tiles."""
        meta = built.meta
        if not len(prior.xyz_city):
            return changes
        records = []
        for tile in sorted(built.layers):  # a tile a call: each answer stays one message
            try:
                docs = client.list_changes(meta.city, [tile], before_ns=meta.start_time_ns)
            except FailedPrecondition as exc:  # its records outgrew a message: judge the other tiles
                log.warning("%s: no verdicts on tile %s: %s", meta.traversal_id, tile, exc)
                continue
            except ServiceUnavailable as exc:
                if exc.field != "UNIMPLEMENTED":
                    raise
                log.warning(
                    "%s: the map-tile service lists no change records; no verdicts", meta.traversal_id
                )
                return changes  # an older service: the drive commits its own changes only
            records += earlier_records(docs, meta.traversal_id)
        new = merge_layers(list(built.layers.values()))
        verdicts = judge_records(records, prior, new, built.views, self.change_config)
        return dataclasses.replace(changes, verdicts=tuple(verdicts))


def fetch_prior(client: MapTileClient, meta: TraversalMeta, tiles: Iterable[TileKey]) -> PriorPoints:
    """The other traversals' points in `tiles`, as a vehicle reads them (one differential fetch per tile).

    A compacted tile comes as its merged voxels and the layers they do not cover, so the cost stays flat
    however many drives saw the tile; one whose merged layer holds this traversal (a re-ingest) comes as
    its traversal layers, the old points of this traversal left out.
    """
    columns: list[dict[str, Any]] = []
    sources: list[str] = []
    for tile in sorted(tiles):
        try:
            for source, cols in _other_layers(client, tile, meta.traversal_id, merged=True):
                sources.append(source)
                columns.append(cols)
        except NotFound:  # the city's first traversal: no prior to compare with
            return PriorPoints.from_layers([])
    return PriorPoints.from_layers(columns, sources)


def _other_layers(
    client: MapTileClient, tile: TileKey, traversal_id: str, merged: bool
) -> list[tuple[str, dict[str, Any]]]:
    """(drive, columns) of `tile`'s layers not `traversal_id`'s (a merged layer is a drive of its own)."""
    x0, y0, x1, y1 = tile.bounds_m
    centre = SE3.from_yaw(0.0, np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0]))
    header, layers = client.get_tiles(tile.city, centre, 1.0, {}, columns=PRIOR_COLUMNS, merged=merged)
    infos = tile_records_from_header(header)
    if merged and any(traversal_id in info.covered_traversal_ids for info in infos.values()):
        return _other_layers(client, tile, traversal_id, merged=False)
    return [
        (lid if infos[lid].covered_traversal_ids else infos[lid].traversal_id, cols)
        for lid, cols in layers.items()
        if infos[lid].traversal_id != traversal_id
    ]


def change_summary(changes: TraversalChanges) -> dict[str, Any]:
    """The job result's account of the changes: tiles, area per kind."""
    kinds = {name: 0.0 for name in KIND_NAMES.values()}
    for change in changes.tiles:
        for bit, name in KIND_NAMES.items():
            kinds[name] += change.area_of(bit)
    return {
        "tiles": [{"tx": c.tile.tx, "ty": c.tile.ty, "score": round(c.score, 4)} for c in changes.tiles],
        "area_m2": kinds,
        "verdicts": {
            "records": len(changes.verdicts),
            "confirmed_cells": sum(len(v.confirmed) for v in changes.verdicts),
            "refuted_cells": sum(len(v.refuted) for v in changes.verdicts),
        },
    }


def summary(built: BuiltTraversal, written: dict[str, Any] | None) -> dict[str, Any]:
    """The job result: what was built, the stage counts, and the commit."""
    meta = built.meta
    return {
        "traversal_id": meta.traversal_id,
        "log_id": meta.log_id,
        "city": meta.city,
        "reconstruction_backend": meta.reconstruction_backend,
        "feature_backend": meta.feature_backend,
        "pca_basis_version": meta.pca_basis_version,
        "oracle": meta.reconstruction_backend == "oracle" or meta.feature_backend == "oracle-semantic",
        "layers": len(built.layers),
        "points": sum(p.point_count for p in built.layers.values()),
        "counts": built.counts.to_json(),
        "commit": written,
    }


def data_roots(values: Sequence[str | Path]) -> tuple[Path, ...]:
    """Normalise configured roots."""
    return tuple(Path(v) for v in values)
