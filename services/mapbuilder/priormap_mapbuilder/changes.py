"""Change detection: compare a newly built traversal with the prior of the tiles it saw.

Three kinds of evidence, each aggregated into 0.5 m cells (`priormap.changes`):

- **removed** (free space): every prior point is projected into the new drive's views; where the view's
  depth at that pixel lies well beyond the point, the view's ray passed through it. A point seen through
  by several views and confirmed by none is contradicted; a cell whose prior points are contradicted in
  number and share is removed. This is a visibility test against depth maps, equivalent to tracing the
  views' rays through the prior's voxels but costing one projection per (prior point, view). Only
  voxels that several earlier drives saw count: what one drive alone put there and a later drive sees
  through is that drive's stereo error, not a surface that went.
- **added** (new occupied space): confident new points with no prior point within `clearance_m`, standing
  above the ground that the prior observed in that very cell, and in front of prior ground in several
  views: the prior saw through where the new surface stands (so new coverage, a facade seen for the
  first time, is not mistaken for change). Ground lies below the cameras: a roof or a tree crown is none.
  The new drive must agree with itself: a point that more of its own views see through than confirm is
  a depth error of one view (stereo noise floating in free space), not a new surface.
- **appearance**: cells whose ground both observed, bright (lane paint, relative to the median ground of
  the drive the point came from: lighting differs between drives) in one drive and with nothing bright
  around in the other: paint removed or added. The prior's ground points there are contradicted like
  seen-through ones, so retrieval stops serving the old paint.

Isolated cells are reconstruction noise: only regions of `min_region_cells` cells count.

Notation: N prior points, V views, P new points.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from priormap.changes import (
    CELLS_PER_TILE,
    CHANGE_CELL_M,
    KIND_ADDED,
    KIND_APPEARANCE,
    KIND_REMOVED,
    VOXELS_PER_TILE,
    TileChange,
    TraversalChanges,
    cells_of,
    voxels_of,
)
from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.mapformat import LayerPoints, TileKey, TraversalMeta
from priormap.typing import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI64, NDArrayU8
from priormap_mapbuilder.view_cull import PointCells


@dataclass(frozen=True)
class ChangeConfig:
    """Thresholds of the three tests and of the region filter.

    Attributes:
        max_depth_m: a view's depth counts as evidence up to this distance.
        background_depth_m: a new point stands in front of prior points up to this far behind it.
        margin_m, rel_margin: a point is seen through when the view's depth exceeds its depth by
            `margin_m + rel_margin * depth`; it is confirmed within the same tolerance.
        min_through_views: views that must see through a prior point to contradict it, and in which a
            new point must stand in front of a prior point to count as added.
        max_self_through_share: an added point's own drive sees through it in at most this share of the
            views that see through or confirm it (1: no self-check).
        min_removed_support: drives that must have seen a prior voxel for its removal to count (a
            merged voxel counts its traversals; 1: any prior point).
        min_cell_points: contradicted or added points a cell needs.
        removed_share: and the share of the cell's prior points that are contradicted.
        clearance_m: an added point has no prior point closer than this.
        min_height_m: and stands this high above the prior's lowest point around its cell.
        min_confidence: added points need this reconstruction confidence.
        ground_band_m: the ground of a cell: points within this of its lowest point.
        appearance_range_m: paint is judged only within this distance of the new drive's cameras (farther,
            a voxel mixes paint and asphalt).
        min_camera_height_m: ground (for paint and for what the prior saw behind a new surface) lies
            at least this far below the nearest camera: a roof or a tree crown is not ground.
        paint_contrast: relative brightness of a cell's brightest ground point that counts as paint.
        appearance_delta: and the cell of the other drive and its neighbours stay this much darker.
        min_region_cells: changed cells a region needs (cells up to 1 m apart join one region).
        evidence_width_px: the width a view's depth map is min-pooled to (memory per view).
    """

    max_depth_m: float = 30.0
    background_depth_m: float = 60.0
    margin_m: float = 0.5
    rel_margin: float = 0.05
    min_through_views: int = 2
    max_self_through_share: float = 0.5
    min_removed_support: int = 2
    min_cell_points: int = 2
    removed_share: float = 0.3
    clearance_m: float = 0.45
    min_height_m: float = 0.25
    min_confidence: float = 0.5
    ground_band_m: float = 0.15
    appearance_range_m: float = 15.0
    min_camera_height_m: float = 0.5
    paint_contrast: float = 1.35
    appearance_delta: float = 0.2
    min_region_cells: int = 4
    evidence_width_px: int = 96

    def __post_init__(self) -> None:
        if self.max_depth_m <= 0 or self.margin_m < 0 or self.rel_margin < 0 or self.clearance_m <= 0:
            raise InvalidArgument("change_config", "depths, margins and clearance must be positive")
        counts = (
            self.min_through_views,
            self.min_cell_points,
            self.min_region_cells,
            self.min_removed_support,
        )
        if min(counts) < 1:
            raise InvalidArgument("change_config", "counts must be >= 1")
        if not 0.0 <= self.max_self_through_share <= 1.0:
            raise InvalidArgument("change_config", "max_self_through_share in [0, 1]")
        if not 0.0 < self.removed_share <= 1.0 or self.evidence_width_px < 8:
            raise InvalidArgument("change_config", "removed_share in (0, 1], evidence width >= 8 px")


@dataclass(frozen=True, eq=False)
class ViewDepth:
    """One view's depth map, min-pooled: the nearest surface the view kept in each block of pixels.

    Attributes:
        cam_T_city: the view's pose, inverted.
        intrinsics: the full-resolution intrinsics.
        pool: block edge in pixels.
        depth_m: (ceil(H / pool), ceil(W / pool)) camera-z depth; inf where the view kept no pixel.
    """

    cam_T_city: SE3
    intrinsics: PinholeIntrinsics
    pool: int
    depth_m: NDArrayF32


def view_depth(
    city_T_cam: SE3, intrinsics: PinholeIntrinsics, z_m: NDArrayF64, keep: NDArrayBool, width_px: int
) -> ViewDepth:
    """Pool a view's kept depths (H, W) to about `width_px` columns."""
    h, w = z_m.shape
    pool = max(1, -(-w // width_px))
    depth = np.where(keep, z_m, np.inf).astype(np.float32)
    ph, pw = -(-h // pool) * pool, -(-w // pool) * pool
    padded = np.full((ph, pw), np.inf, np.float32)
    padded[:h, :w] = depth
    pooled = padded.reshape(ph // pool, pool, pw // pool, pool).min(axis=(1, 3))
    return ViewDepth(city_T_cam.inverse(), intrinsics, pool, np.ascontiguousarray(pooled))


@dataclass(frozen=True, eq=False)
class PriorPoints:
    """The prior of the tiles a traversal saw: every other traversal's points (N,).

    Attributes:
        xyz_city: (N, 3) points.
        rgb: (N, 3) their colours.
        source: (N,) which drive each point came from (a merged layer counts as one): brightness is
            judged against the median ground of the point's own drive, whose lighting it shares.
        traversals: (N,) the drives each point stands for (a merged voxel's traversal count, 1 for a
            traversal's own layer); None: unknown, every voxel counts as seen by enough drives.
    """

    xyz_city: NDArrayF64
    rgb: NDArrayU8
    source: NDArrayI64 | None = None
    traversals: NDArrayI64 | None = None

    @classmethod
    def from_layers(
        cls, layers: Iterable[Mapping[str, np.ndarray]], sources: Sequence[str] = ()
    ) -> PriorPoints:
        """Concatenate stored layer columns (`xyz_city`, `rgb`, optionally `traversal_count`).

        `sources` names each layer's drive.
        """
        cols = list(layers)
        if not cols:
            return cls(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
        xyz = np.concatenate([np.asarray(c["xyz_city"], np.float64) for c in cols])
        rgb = np.concatenate([np.asarray(c["rgb"], np.uint8) for c in cols])
        counted = all("traversal_count" in c for c in cols)
        traversals = (
            np.concatenate([np.asarray(c["traversal_count"], np.int64) for c in cols]) if counted else None
        )
        if not sources:
            return cls(xyz, rgb, None, traversals)
        if len(sources) != len(cols):
            raise InvalidArgument("sources", f"{len(sources)} names for {len(cols)} layers")
        _, index = np.unique(np.asarray(sources), return_inverse=True)
        source = np.repeat(index.astype(np.int64), [len(c["xyz_city"]) for c in cols])
        return cls(xyz, rgb, source, traversals)

    def voxel_support(self) -> NDArrayI64 | None:
        """(N,) per point, the drives that saw its 0.2 m voxel (None when traversal counts are unknown).

        Summed over the sources, each one's largest traversal count in the voxel.
        """
        if self.traversals is None:
            return None
        keys = _voxel_keys(voxels_of(self.xyz_city))
        source = np.zeros(len(keys), np.int64) if self.source is None else self.source
        order = np.lexsort((source, keys))
        k, src = keys[order], source[order]
        new_pair = np.r_[True, (k[1:] != k[:-1]) | (src[1:] != src[:-1])]
        pair_start = np.flatnonzero(new_pair)
        best = np.maximum.reduceat(self.traversals[order], pair_start)  # per (voxel, source)
        new_voxel = np.r_[True, k[pair_start[1:]] != k[pair_start[:-1]]]
        total = np.add.reduceat(best, np.flatnonzero(new_voxel))  # per voxel, over its sources
        support = np.empty(len(keys), np.int64)
        support[order] = total[(np.cumsum(new_voxel) - 1)[np.cumsum(new_pair) - 1]]
        return support


def _voxel_keys(voxels: NDArrayI64) -> NDArrayI64:
    """One int64 per 0.2 m voxel (x, y within +-2^20 voxels, 210 km; z within +-2^20)."""
    v = voxels + (1 << 20)
    keys: NDArrayI64 = (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]
    return keys


@dataclass(frozen=True, eq=False)
class CandidateViews:
    """Per candidate new point (P,), counts of the new drive's views.

    Attributes:
        occludes: views in which it stands in front of prior *ground* at its pixel: the prior saw that
            ground, so nothing stood where the new surface is. (Any prior point would not do: a
            building's far facade, seen from another street, lies behind its near facade, which the
            prior may simply never have seen.)
        through: views whose depth at its pixel lies beyond it (the drive saw through it itself);
        confirmed: views whose depth there is its own.
    """

    occludes: NDArrayI64
    through: NDArrayI64
    confirmed: NDArrayI64

    def added(self, cfg: ChangeConfig) -> NDArrayBool:
        """(P,) candidates that stand where the prior saw through, and that their own drive agrees with."""
        seen = self.through + self.confirmed
        agreed = self.through <= cfg.max_self_through_share * seen
        return (self.occludes >= cfg.min_through_views) & agreed


def visibility(
    prior: NDArrayF64,
    prior_ground: NDArrayBool,
    candidates: NDArrayF64,
    views: Sequence[ViewDepth],
    cfg: ChangeConfig,
) -> tuple[NDArrayBool, CandidateViews]:
    """Both tests against the new drive's views, one projection of the prior per view.

    Returns:
        (N,) prior points that at least `min_through_views` views see through and none confirms;
        the candidates' view counts (`CandidateViews`).
    """
    through = np.zeros(len(prior), np.int32)
    confirmed = np.zeros(len(prior), np.int32)
    occludes = np.zeros(len(candidates), np.int64)
    c_through, c_confirmed = np.zeros_like(occludes), np.zeros_like(occludes)
    cells, c_cells = PointCells(prior), PointCells(candidates)
    for view in views:
        idx = cells.in_view(view.cam_T_city, view.intrinsics, cfg.background_depth_m)
        if not idx.size:
            continue
        hit, pixel, depth_at, z = _project(view, prior[idx], cfg.background_depth_m)
        tol = cfg.margin_m + cfg.rel_margin * z
        tested = z <= cfg.max_depth_m
        through[idx[hit[tested]]] += (depth_at > z + tol)[tested]
        confirmed[idx[hit[tested]]] += (np.abs(depth_at - z) <= tol)[tested]
        c_idx = c_cells.in_view(view.cam_T_city, view.intrinsics, cfg.max_depth_m)
        if c_idx.size and hit.size:
            farthest = np.zeros(view.depth_m.size)
            ground = prior_ground[idx[hit]]
            np.maximum.at(farthest, pixel[ground], z[ground])
            c_hit, c_pixel, c_depth_at, c_z = _project(view, candidates[c_idx], cfg.max_depth_m)
            c_tol = cfg.margin_m + cfg.rel_margin * c_z
            occludes[c_idx[c_hit]] += farthest[c_pixel] > c_z + c_tol
            c_through[c_idx[c_hit]] += c_depth_at > c_z + c_tol
            c_confirmed[c_idx[c_hit]] += np.abs(c_depth_at - c_z) <= c_tol
    seen_through = (through >= cfg.min_through_views) & (confirmed == 0)
    return seen_through, CandidateViews(occludes, c_through, c_confirmed)


def _project(
    view: ViewDepth, xyz: NDArrayF64, max_depth_m: float
) -> tuple[NDArrayI64, NDArrayI64, NDArrayF32, NDArrayF64]:
    """Points inside the view where it has a depth: their indices, pooled pixels, that depth, their z."""
    cam = view.cam_T_city.transform_points(xyz)
    k = view.intrinsics
    z = cam[:, 2]
    front = (z > 0.5) & (z <= max_depth_m)
    u = np.floor((k.fx_px * cam[:, 0] / np.where(front, z, 1.0) + k.cx_px) / view.pool).astype(np.int64)
    v = np.floor((k.fy_px * cam[:, 1] / np.where(front, z, 1.0) + k.cy_px) / view.pool).astype(np.int64)
    h, w = view.depth_m.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    hit = np.flatnonzero(inside)
    depth_at = view.depth_m[v[hit], u[hit]]
    finite = np.isfinite(depth_at)
    hit = hit[finite]
    return hit, v[hit] * w + u[hit], depth_at[finite], z[hit]


def _cell_ids(cells: NDArrayI64) -> NDArrayI64:
    """One int64 per 0.5 m cell (x, y within +-2^30 cells)."""
    return (cells[:, 0] << 32) + (cells[:, 1] & 0xFFFFFFFF)


def _cell_xy(ids: NDArrayI64) -> tuple[NDArrayI64, NDArrayI64]:
    """The cells (x, y) of `_cell_ids`."""
    y = (ids & 0xFFFFFFFF).astype(np.int64)
    return ids >> 32, np.where(y >= 1 << 31, y - (1 << 32), y)


def _per_cell(ids: NDArrayI64, values: NDArrayF64 | None = None) -> tuple[NDArrayI64, NDArrayF64]:
    """Distinct cell ids and, per cell, the count (or sum of `values`)."""
    uniq, inv = np.unique(ids, return_inverse=True)
    weights = None if values is None else values
    return uniq, np.bincount(inv, weights=weights, minlength=len(uniq)).astype(np.float64)


def removed_cells(prior: PriorPoints, through: NDArrayBool, cfg: ChangeConfig) -> NDArrayI64:
    """Cell ids whose prior points, of voxels enough drives saw, are contradicted in number and share."""
    ids = _cell_ids(cells_of(prior.xyz_city))
    all_ids, all_count = _per_cell(ids)
    support = prior.voxel_support() if cfg.min_removed_support > 1 else None  # 1: every voxel counts
    persistent = through if support is None else through & (support >= cfg.min_removed_support)
    hit_ids, hit_count = _per_cell(ids[persistent])
    total = all_count[np.searchsorted(all_ids, hit_ids)]
    return hit_ids[(hit_count >= cfg.min_cell_points) & (hit_count >= cfg.removed_share * total)]


def clear_points(
    prior: PriorPoints, prior_ground: NDArrayBool, new: LayerPoints, tree: cKDTree, cfg: ChangeConfig
) -> NDArrayBool:
    """(P,) confident new points clear of the prior and above the ground it saw in their cell.

    The cell's own ground: where the prior saw none (a facade's foot, first seen now), a new surface
    is new coverage, not a change.
    """
    xyz = new.xyz_city.astype(np.float64)
    if not len(xyz):
        return np.zeros(0, bool)
    confident = new.confidence.astype(np.float32) >= cfg.min_confidence
    dist, _ = tree.query(xyz, k=1, distance_upper_bound=cfg.clearance_m)
    clear = confident & ~np.isfinite(dist)
    floor_ids, floor_z = _cell_min_z(prior.xyz_city[prior_ground])
    if not len(floor_ids):
        return np.zeros(len(xyz), bool)
    ids = _cell_ids(cells_of(xyz))
    pos = np.clip(np.searchsorted(floor_ids, ids), 0, len(floor_ids) - 1)
    seen = floor_ids[pos] == ids
    out: NDArrayBool = clear & seen & (xyz[:, 2] >= floor_z[pos] + cfg.min_height_m)
    return out


def _cell_min_z(xyz: NDArrayF64) -> tuple[NDArrayI64, NDArrayF64]:
    """Per cell, the lowest z; sorted cell ids."""
    ids = _cell_ids(cells_of(xyz))
    z = xyz[:, 2]
    order = np.lexsort((z, ids))
    ids, z = ids[order], z[order]
    first = np.r_[True, ids[1:] != ids[:-1]]
    return ids[first], z[first]


def _ground_mask(xyz: NDArrayF64, band_m: float) -> NDArrayBool:
    """(N,) points within `band_m` of their cell's lowest point."""
    ids = _cell_ids(cells_of(xyz))
    floor_ids, floor_z = _cell_min_z(xyz)
    ground: NDArrayBool = xyz[:, 2] <= floor_z[np.searchsorted(floor_ids, ids)] + band_m
    return ground


def _relative_luma(rgb: NDArrayU8, source: NDArrayI64 | None) -> NDArrayF64:
    """(N,) luma over the median luma of the same source (each drive has its own lighting)."""
    luma: NDArrayF64 = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    if source is None:
        source = np.zeros(len(luma), np.int64)
    names, index = np.unique(source, return_inverse=True)
    medians = np.array([np.median(luma[index == i]) for i in range(len(names))])
    rel: NDArrayF64 = luma / np.maximum(medians[index], 1.0)
    return rel


def _road_ground(xyz: NDArrayF64, cams: NDArrayF64, cfg: ChangeConfig) -> NDArrayBool:
    """(N,) ground points (`_ground_mask`) lying `min_camera_height_m` below the nearest camera.

    A cell whose lowest point is a roof or a tree crown (its ground never seen) has no ground.
    """
    ground = _ground_mask(xyz, cfg.ground_band_m)
    if not len(cams) or not ground.any():
        return np.zeros(len(xyz), bool)
    _, nearest = cKDTree(cams[:, :2]).query(xyz[ground, :2], k=1)
    ground[ground] = xyz[ground, 2] <= cams[nearest, 2] - cfg.min_camera_height_m
    return ground


def _ground_brightness(
    xyz: NDArrayF64, rgb: NDArrayU8, ground: NDArrayBool, source: NDArrayI64 | None = None
) -> tuple[NDArrayI64, NDArrayF64, NDArrayF64]:
    """Per cell: ids, ground height, brightest ground point relative to its drive's median ground.

    The brightest point, not the mean: a 15 cm line of paint is a few voxels of a 0.5 m cell.
    """
    ids = _cell_ids(cells_of(xyz))
    floor_ids, floor_z = _cell_min_z(xyz)
    if not ground.any():
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    rel = _relative_luma(rgb[ground], None if source is None else source[ground])
    uniq, inv = np.unique(ids[ground], return_inverse=True)
    brightest = np.zeros(len(uniq))
    np.maximum.at(brightest, inv, rel)
    return uniq, floor_z[np.searchsorted(floor_ids, uniq)], brightest


def _around_max(ids: NDArrayI64, values: NDArrayF64, at: NDArrayI64) -> NDArrayF64:
    """Per cell of `at`, the largest value of `ids` in its 3 x 3 neighbourhood (-inf where none)."""
    x, y = _cell_xy(at)
    best = np.full(len(at), -np.inf)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            near = _cell_ids(np.stack([x + dx, y + dy], axis=1))
            pos = np.clip(np.searchsorted(ids, near), 0, len(ids) - 1)
            best = np.maximum(best, np.where(ids[pos] == near, values[pos], -np.inf))
    return best


def appearance_cells(
    prior: PriorPoints, prior_ground: NDArrayBool, new: LayerPoints, cams: NDArrayF64, cfg: ChangeConfig
) -> NDArrayI64:
    """Cells where paint went or came: bright in one drive, nothing bright around them in the other.

    Comparing with the other drive's 3 x 3 neighbourhood, not its cell, keeps paint that merely falls
    into the next cell (a different sampling of the same line) from counting. Only road-level ground
    (`_road_ground`) within `appearance_range_m` of the new drive's cameras `cams` is judged.
    """
    new_xyz = new.xyz_city.astype(np.float64)
    a_ids, a_z, a_rel = _ground_brightness(prior.xyz_city, prior.rgb, prior_ground, prior.source)
    b_ids, b_z, b_rel = _ground_brightness(new_xyz, new.rgb, _road_ground(new_xyz, cams, cfg))
    if not len(a_ids) or not len(b_ids):
        return np.zeros(0, np.int64)
    common, ia, ib = np.intersect1d(a_ids, b_ids, assume_unique=True, return_indices=True)
    same_ground = np.abs(a_z[ia] - b_z[ib]) <= cfg.ground_band_m
    plain = cfg.paint_contrast - cfg.appearance_delta
    went = (a_rel[ia] >= cfg.paint_contrast) & (_around_max(b_ids, b_rel, common) < plain)
    came = (b_rel[ib] >= cfg.paint_contrast) & (_around_max(a_ids, a_rel, common) < plain)
    return _within(common[same_ground & (went | came)], cams, cfg.appearance_range_m)


def keep_regions(ids: NDArrayI64, min_cells: int) -> NDArrayI64:
    """The cells of regions of at least `min_cells` cells; cells up to two apart (1 m) join one region.

    A row of cones 1.5 m apart is one region; a lone cell with nothing within 1 m is noise.
    """
    if not ids.size or min_cells <= 1:
        return ids
    x, y = _cell_xy(ids)
    x0, y0 = x.min(), y.min()
    grid = np.zeros((int(x.max() - x0) + 1, int(y.max() - y0) + 1), bool)
    grid[x - x0, y - y0] = True
    labels, _ = ndimage.label(
        ndimage.binary_dilation(grid, np.ones((3, 3), bool)), structure=np.ones((3, 3), bool)
    )
    sizes = np.bincount(labels.ravel())
    kept: NDArrayI64 = ids[sizes[labels[x - x0, y - y0]] >= min_cells]
    return kept


def detect_changes(
    meta: TraversalMeta,
    prior: PriorPoints,
    new_layers: Mapping[TileKey, LayerPoints],
    views: Sequence[ViewDepth],
    cfg: ChangeConfig | None = None,
) -> TraversalChanges:
    """What the new traversal found changed, per tile of its layers (tiles without change are left out)."""
    cfg = cfg or ChangeConfig()
    if not len(prior.xyz_city) or not new_layers:
        return TraversalChanges(meta.traversal_id, meta.city, meta.start_time_ns, ())
    merged = merge_layers(list(new_layers.values()))
    cams = np.stack([v.cam_T_city.inverse().translation for v in views]) if views else np.zeros((0, 3))
    prior_ground = _road_ground(prior.xyz_city, cams, cfg)
    clear = np.flatnonzero(clear_points(prior, prior_ground, merged, cKDTree(prior.xyz_city), cfg))
    candidates = merged.xyz_city[clear].astype(np.float64)
    through, seen = visibility(prior.xyz_city, prior_ground, candidates, views, cfg)
    added = candidates[seen.added(cfg)]
    found = {
        KIND_REMOVED: removed_cells(prior, through, cfg),
        KIND_ADDED: _count_cells(added, cfg.min_cell_points),
        KIND_APPEARANCE: appearance_cells(prior, prior_ground, merged, cams, cfg),
    }
    # An object's base that came or went also changes how the ground looks there: not a repaint.
    solid = _dilate(np.concatenate([found[KIND_REMOVED], found[KIND_ADDED]]))
    found[KIND_APPEARANCE] = found[KIND_APPEARANCE][~np.isin(found[KIND_APPEARANCE], solid)]
    found = {kind: keep_regions(ids, cfg.min_region_cells) for kind, ids in found.items()}
    observed = np.intersect1d(
        np.unique(_cell_ids(cells_of(prior.xyz_city))), np.unique(_cell_ids(cells_of(merged.xyz_city)))
    )
    voxels = voxels_of(prior.xyz_city[stale_points(prior, prior_ground, through, found)])
    tiles = [_tile_change(key, found, observed, voxels) for key in sorted(new_layers)]
    return TraversalChanges(
        meta.traversal_id, meta.city, meta.start_time_ns, tuple(t for t in tiles if t is not None)
    )


def stale_points(
    prior: PriorPoints, ground: NDArrayBool, through: NDArrayBool, found: Mapping[int, NDArrayI64]
) -> NDArrayBool:
    """(N,) prior points the new drive contradicted.

    Those seen through in a removed cell, and the ground of a cell whose paint went or came (its old
    look; the new drive's own points show the new one).
    """
    ids = _cell_ids(cells_of(prior.xyz_city))
    removed = through & np.isin(ids, found[KIND_REMOVED])
    restyled = ground & np.isin(ids, found[KIND_APPEARANCE])
    stale: NDArrayBool = removed | restyled
    return stale


def _within(ids: NDArrayI64, cams: NDArrayF64, range_m: float) -> NDArrayI64:
    """The cells whose centre lies within `range_m` (in x, y) of a camera centre of `cams`."""
    if not ids.size or not len(cams):
        return ids[:0]
    x, y = _cell_xy(ids)
    centres = (np.stack([x, y], axis=1) + 0.5) * CHANGE_CELL_M
    dist, _ = cKDTree(cams[:, :2]).query(centres, k=1)
    near: NDArrayI64 = ids[dist <= range_m]
    return near


def _dilate(ids: NDArrayI64) -> NDArrayI64:
    """The cells and their 8 neighbours."""
    x, y = _cell_xy(ids)
    offsets = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    cells = np.concatenate([np.stack([x + dx, y + dy], axis=1) for dx, dy in offsets])
    return np.unique(_cell_ids(cells))


def merge_layers(layers: list[LayerPoints]) -> LayerPoints:
    """The points of several layers as one."""
    return LayerPoints(
        np.concatenate([p.xyz_city for p in layers]),
        np.concatenate([p.confidence for p in layers]),
        np.concatenate([p.rgb for p in layers]),
        np.concatenate([p.descriptor for p in layers]),
    )


def _count_cells(xyz: NDArrayF32 | NDArrayF64, min_points: int) -> NDArrayI64:
    if not len(xyz):
        return np.zeros(0, np.int64)
    ids, count = _per_cell(_cell_ids(cells_of(xyz)))
    return ids[count >= min_points]


def _tile_change(
    tile: TileKey, found: Mapping[int, NDArrayI64], observed: NDArrayI64, voxels: NDArrayI64
) -> TileChange | None:
    """The tile's share of the changed cells and contradicted voxels; None when it has none."""

    def in_tile(ids: NDArrayI64) -> NDArrayI64:
        x, y = _cell_xy(ids)
        own: NDArrayI64 = ids[(x // CELLS_PER_TILE == tile.tx) & (y // CELLS_PER_TILE == tile.ty)]
        return own

    per_kind = {kind: in_tile(ids) for kind, ids in found.items()}
    ids = np.unique(np.concatenate(list(per_kind.values())))
    if not ids.size:
        return None
    kinds = np.zeros(len(ids), np.uint8)
    for kind, kind_ids in per_kind.items():
        kinds[np.isin(ids, kind_ids)] |= np.uint8(kind)
    x, y = _cell_xy(ids)
    own = (voxels[:, 0] // VOXELS_PER_TILE == tile.tx) & (voxels[:, 1] // VOXELS_PER_TILE == tile.ty)
    return TileChange(
        tile=tile,
        cells=np.stack([x, y], axis=1),
        kinds=kinds,
        contradicted_voxels=np.unique(voxels[own], axis=0),
        observed_cells=max(len(in_tile(observed)), len(ids)),
    )
