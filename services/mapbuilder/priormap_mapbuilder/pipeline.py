"""Vision-only prior-map construction of one traversal (docs/design.md §1), chunk by chunk.

Chunks → reconstruction → metric scale → confidence, multi-view consistency, range and dynamic-object
filters → features and PCA → 0.2 m voxels → 50 m tile layers.

Every stage counts its points; where the drive has LiDAR, the reconstruction's depth error against it is
measured on the points that pass the confidence filter.

Notation:
    V: views of a chunk.
    N: points (pixels) of a view or a chunk.
    C: raw feature width; D: descriptor width of the map.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from priormap.errors import InvalidArgument
from priormap.mapformat import (
    DEFAULT_DESCRIPTOR_DIM,
    TILE_SIZE_M,
    VOXEL_SIZE_M,
    LayerPoints,
    TileKey,
    TraversalMeta,
)
from priormap.typing import NDArrayBool, NDArrayF32, NDArrayF64
from priormap_mapbuilder import BUILDER_VERSION
from priormap_mapbuilder.changes import ViewDepth, view_depth
from priormap_mapbuilder.consistency import ConsistencyConfig, confirming_views
from priormap_mapbuilder.drive import Chunk, Drive
from priormap_mapbuilder.features.base import FeatureBackend
from priormap_mapbuilder.masking import box_mask
from priormap_mapbuilder.pca import PcaBasis, PcaStore, fit_pca
from priormap_mapbuilder.reconstruction.base import Reconstruction, ReconstructionBackend
from priormap_mapbuilder.voxel import VoxelAccumulator

MIN_SCALE_BASELINE_M = 0.05  # below this ego motion the chunk's scale is not observable


@dataclass(frozen=True)
class BuildConfig:
    """Filters and pooling of the construction.

    Attributes:
        min_confidence: keep points with confidence >= this.
        consistency: keep points that neighbouring views of the chunk confirm (`consistency`; its
            `min_views=0` turns the check off).
        min_range_m: keep points at least this far from their camera.
        max_range_m: and at most this far.
        mask_dynamic: drop pixels inside the projected boxes of dynamic objects.
        dynamic_margin_px: and this many pixels around them (the stereo window's half width and one
            more: nearer, the background takes the object's depth).
        voxel_size_m: pooling cell.
        descriptor_dim: D of the map.
        pca_fit_points: feature samples a new PCA basis is fitted on.
        seed: seed of the PCA subsample.
        evidence_width_px: keep each view's kept depths, min-pooled to this width, for change
            detection (`changes.py`); 0 keeps none.
    """

    min_confidence: float = 0.5
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    min_range_m: float = 0.6
    max_range_m: float = 60.0
    mask_dynamic: bool = True
    dynamic_margin_px: int = 3
    voxel_size_m: float = VOXEL_SIZE_M
    descriptor_dim: int = DEFAULT_DESCRIPTOR_DIM
    pca_fit_points: int = 200_000
    seed: int = 0
    evidence_width_px: int = 96

    def __post_init__(self) -> None:
        if not 0 <= self.min_range_m < self.max_range_m:
            raise InvalidArgument("min_range_m", "need 0 <= min_range_m < max_range_m")
        if self.dynamic_margin_px < 0:
            raise InvalidArgument("dynamic_margin_px", f"must be >= 0, got {self.dynamic_margin_px}")
        if (TILE_SIZE_M / self.voxel_size_m) % 1 > 1e-9:
            raise InvalidArgument("voxel_size_m", f"must divide the {TILE_SIZE_M:g} m tile")


@dataclass
class StageCounts:
    """What each stage did (the job result carries these)."""

    chunks: int = 0
    views: int = 0
    points_in: int = 0
    kept_confidence: int = 0
    kept_consistent: int = 0
    kept_range: int = 0
    kept_dynamic: int = 0
    voxels_out: int = 0
    layers: int = 0
    chunks_without_scale: int = 0
    alpha_min: float = math.inf
    alpha_max: float = -math.inf
    lidar_points: int = 0
    lidar_median_abs_rel: float = math.nan
    lidar_median_abs_rel_30m: float = math.nan
    _lidar_errors: list[NDArrayF32] = field(default_factory=list, repr=False)
    _lidar_depths: list[NDArrayF32] = field(default_factory=list, repr=False)

    def to_json(self) -> dict[str, float | int | None]:
        """Plain numbers (NaN/inf as None)."""
        out: dict[str, float | int | None] = {}
        for key, value in asdict(self).items():
            if key.startswith("_"):
                continue
            out[key] = None if isinstance(value, float) and not math.isfinite(value) else value
        return out

    def finish_lidar(self) -> None:
        """Summarise the collected LiDAR depth errors."""
        if self._lidar_errors:
            err = np.concatenate(self._lidar_errors)
            depth = np.concatenate(self._lidar_depths)
            self.lidar_points = int(err.size)
            if err.size:
                self.lidar_median_abs_rel = float(np.median(err))
            near = err[depth <= 30.0]
            if near.size:
                self.lidar_median_abs_rel_30m = float(np.median(near))


@dataclass(frozen=True, eq=False)
class BuiltTraversal:
    """The layers of one traversal, ready to write."""

    meta: TraversalMeta
    layers: dict[TileKey, LayerPoints]
    counts: StageCounts
    views: tuple[ViewDepth, ...] = ()  # each view's depths, the evidence of change detection


def chunk_scale(recon: Reconstruction, chunk: Chunk) -> float | None:
    """The chunk's metric scale `alpha = |t_K - t_1| / |t̂_K - t̂_1|`; None when the ego barely moved.

    t are dataset and t̂ predicted camera positions of the first and last view of the chunk's first camera
    (the first and last view overall when the chunk has one timestamp).
    """
    t_count = len(chunk.timestamps_ns)
    first, last = (0, (t_count - 1) * len(chunk.cameras)) if t_count > 1 else (0, len(chunk.views) - 1)
    if first == last:
        return None
    t1, tk = chunk.views[first].city_T_cam.translation, chunk.views[last].city_T_cam.translation
    p1, pk = recon.world_T_cam_pred[first, :3, 3], recon.world_T_cam_pred[last, :3, 3]
    dataset, predicted = float(np.linalg.norm(tk - t1)), float(np.linalg.norm(pk - p1))
    if dataset < MIN_SCALE_BASELINE_M or predicted <= 1e-9:
        return None
    return dataset / predicted


@dataclass
class _Pending:
    xyz: list[NDArrayF64] = field(default_factory=list)
    base: list[NDArrayF64] = field(default_factory=list)  # (N, 4): confidence, r, g, b
    raw: list[NDArrayF32] = field(default_factory=list)  # (N, C)


class TraversalBuilder:
    """Builds one traversal's layers from a drive with the chosen backends."""

    def __init__(
        self,
        reconstruction: ReconstructionBackend,
        features: FeatureBackend,
        config: BuildConfig | None = None,
        pca_store: PcaStore | None = None,
        pca_version: str = "",
    ) -> None:
        """Choose the backends.

        Args:
            reconstruction: depth backend.
            features: feature backend.
            config: filters and pooling.
            pca_store: where bases live (needed when the feature width differs from D).
            pca_version: use this stored basis; empty: the backend's current one (fitted here if none).
        """
        self.reconstruction = reconstruction
        self.features = features
        self.config = config or BuildConfig()
        self.pca_store = pca_store
        self.basis: PcaBasis | None = None
        self.needs_pca = features.dim not in (0, self.config.descriptor_dim)
        if self.needs_pca:
            if pca_store is None:
                raise InvalidArgument("pca_dir", f"{features.name} features need a PCA store")
            self.basis = pca_store.load(pca_version) if pca_version else pca_store.current(features.name)
            if self.basis is not None and (
                self.basis.in_dim != features.dim or self.basis.out_dim != self.config.descriptor_dim
            ):
                raise InvalidArgument(
                    "pca_basis_version",
                    f"{self.basis.version} maps {self.basis.in_dim} -> "
                    f"{self.basis.out_dim}, need {features.dim} -> {self.config.descriptor_dim}",
                )

    def build(
        self, drive: Drive, progress: Callable[[int, int, StageCounts], None] | None = None
    ) -> BuiltTraversal:
        """Run every chunk of `drive`; returns the layers and the stage counts (nothing is written)."""
        cfg = self.config
        counts = StageCounts()
        acc = VoxelAccumulator(cfg.voxel_size_m)
        pending = _Pending()
        evidence: list[ViewDepth] = []
        for chunk in drive.chunks():
            recon = self.reconstruction.reconstruct(chunk)
            alpha = chunk_scale(recon, chunk)
            if alpha is None:
                counts.chunks_without_scale += 1
                alpha = 1.0
            counts.alpha_min, counts.alpha_max = min(counts.alpha_min, alpha), max(counts.alpha_max, alpha)
            for xyz, base, desc in self._view_points(chunk, recon, alpha, counts, evidence):
                if self.needs_pca and self.basis is None:
                    pending.xyz.append(xyz)
                    pending.base.append(base)
                    pending.raw.append(desc)
                    if sum(len(r) for r in pending.raw) >= cfg.pca_fit_points:
                        self._fit_and_flush(pending, acc)
                else:
                    acc.add(xyz, np.concatenate([base, self._descriptors(desc)], axis=1))
            counts.chunks += 1
            if progress is not None:
                progress(counts.chunks, drive.num_chunks, counts)
        if pending.raw:
            self._fit_and_flush(pending, acc)
        counts.finish_lidar()
        layers = self._layers(acc, drive.city, counts)
        start_ns, end_ns = drive.time_span_ns
        meta = TraversalMeta(
            traversal_id=drive.log_id,
            log_id=drive.log_id,
            city=drive.city,
            start_time_ns=start_ns,
            end_time_ns=end_ns,
            builder_version=BUILDER_VERSION,
            feature_backend=self.features.name,
            pca_basis_version=self.basis.version if self.basis is not None else "",
            descriptor_dim=cfg.descriptor_dim,
            reconstruction_backend=self.reconstruction.name,
        )
        return BuiltTraversal(meta, layers, counts, tuple(evidence))

    def _view_points(
        self,
        chunk: Chunk,
        recon: Reconstruction,
        alpha: float,
        counts: StageCounts,
        evidence: list[ViewDepth],
    ) -> Iterator[tuple[NDArrayF64, NDArrayF64, NDArrayF32]]:
        """Per view, its filtered city-frame points: (N, 3) xyz, (N, 4) conf+rgb, (N, C) raw features.

        Each view's kept depths are appended to `evidence` (when the config keeps them).

        One view at a time, so memory follows a view, not a chunk, at full AV2 resolution.
        """
        cfg = self.config
        for view, local in zip(chunk.views, recon.local_points_m, strict=True):
            if local.shape[:2] != view.size_hw:
                raise InvalidArgument(
                    "reconstruction", f"{view.camera}: points {local.shape[:2]}, image {view.size_hw}"
                )
        confirmed = (
            confirming_views(chunk, recon, alpha, cfg.consistency) if cfg.consistency.min_views else None
        )
        for i, (view, local, conf) in enumerate(
            zip(chunk.views, recon.local_points_m, recon.confidence, strict=True)
        ):
            counts.views += 1
            counts.points_in += int(conf.size)
            points = local.astype(np.float64) * alpha  # (H, W, 3), metres
            keep = np.isfinite(conf) & (conf >= cfg.min_confidence) & np.all(np.isfinite(points), axis=-1)
            counts.kept_confidence += int(keep.sum())
            if view.lidar_depth is not None:  # the backend's depth, before the consistency check
                self._lidar_error(
                    view.lidar_depth.uv_px, view.lidar_depth.depth_m, points[..., 2], keep, counts
                )
            if confirmed is not None:
                keep &= confirmed[i] >= cfg.consistency.min_views
            counts.kept_consistent += int(keep.sum())
            dist = np.linalg.norm(points, axis=-1)
            keep &= (dist >= cfg.min_range_m) & (dist <= cfg.max_range_m) & (points[..., 2] > 0)
            counts.kept_range += int(keep.sum())
            if cfg.mask_dynamic and len(view.dynamic_corners_cam_m):
                keep &= ~box_mask(view.dynamic_corners_cam_m, view.intrinsics, cfg.dynamic_margin_px)
            counts.kept_dynamic += int(keep.sum())
            if cfg.evidence_width_px:
                evidence.append(
                    view_depth(view.city_T_cam, view.intrinsics, points[..., 2], keep, cfg.evidence_width_px)
                )
            rows, cols = np.nonzero(keep)
            xyz = view.city_T_cam.transform_points(points[rows, cols])
            rgb = view.image[rows, cols].astype(np.float64)
            base = np.concatenate([conf[rows, cols, None].astype(np.float64), rgb], axis=1)
            fmap = self.features.extract(view)
            feats = fmap.sample(rows, cols) if fmap is not None else np.zeros((rows.size, 0), np.float32)
            yield xyz, base, feats

    @staticmethod
    def _lidar_error(
        uv: NDArrayF32,
        depth_m: NDArrayF32,
        pred_z: NDArrayF64,
        keep: NDArrayBool,
        counts: StageCounts,
    ) -> None:
        rows, cols = np.floor(uv[:, 1]).astype(np.int64), np.floor(uv[:, 0]).astype(np.int64)
        ok = keep[rows, cols] & (depth_m >= 0.6) & (depth_m <= 60.0)
        err = np.abs(pred_z[rows[ok], cols[ok]] - depth_m[ok]) / depth_m[ok]
        counts._lidar_errors.append(err.astype(np.float32))
        counts._lidar_depths.append(depth_m[ok])

    def _descriptors(self, raw: NDArrayF32) -> NDArrayF64:
        d = self.config.descriptor_dim
        if self.features.dim == 0:
            return np.zeros((raw.shape[0], d))
        if not self.needs_pca:
            return raw.astype(np.float64)
        assert self.basis is not None
        return self.basis.project(raw).astype(np.float64)

    def _fit_and_flush(self, pending: _Pending, acc: VoxelAccumulator) -> None:
        raw = np.concatenate(pending.raw)
        rng = np.random.default_rng(self.config.seed)
        sample = (
            raw[rng.choice(raw.shape[0], self.config.pca_fit_points, replace=False)]
            if raw.shape[0] > self.config.pca_fit_points
            else raw
        )
        self.basis = fit_pca(sample, self.config.descriptor_dim, self.features.name)
        assert self.pca_store is not None
        self.pca_store.save(self.basis)
        for xyz, base, feat in zip(pending.xyz, pending.base, pending.raw, strict=True):
            acc.add(xyz, np.concatenate([base, self._descriptors(feat)], axis=1))
        pending.xyz.clear()
        pending.base.clear()
        pending.raw.clear()

    def _layers(self, acc: VoxelAccumulator, city: str, counts: StageCounts) -> dict[TileKey, LayerPoints]:
        sums = acc.result()
        xyz, attrs = sums.means()
        counts.voxels_out = int(xyz.shape[0])
        xyz32 = xyz.astype(np.float32)
        tx = np.floor(xyz32[:, 0].astype(np.float64) / TILE_SIZE_M).astype(np.int64)
        ty = np.floor(xyz32[:, 1].astype(np.float64) / TILE_SIZE_M).astype(np.int64)
        layers: dict[TileKey, LayerPoints] = {}
        order = np.lexsort((ty, tx))
        tiles = np.stack([tx[order], ty[order]], axis=1)
        change = np.any(tiles[1:] != tiles[:-1], axis=1)
        bounds = [*np.flatnonzero(np.r_[True, change]).tolist(), len(order)] if len(order) else [0]
        for i in range(len(bounds) - 1):
            idx = order[bounds[i] : bounds[i + 1]]
            tile = TileKey(city, int(tx[idx[0]]), int(ty[idx[0]]))
            layers[tile] = LayerPoints(
                np.ascontiguousarray(xyz32[idx]),
                np.clip(attrs[idx, 0], 0.0, 1.0).astype(np.float16),
                np.clip(np.rint(attrs[idx, 1:4]), 0, 255).astype(np.uint8),
                np.ascontiguousarray(attrs[idx, 4:].astype(np.float16)),
            ).in_stored_order(tile)
        counts.layers = len(layers)
        return layers
