"""A new drive's verdict on earlier change records: does it agree with what an earlier drive found?

One drive's finding may be its own stereo noise or a transient object; a change should count once a
second drive agrees. Repeated flags cannot be the test: once the first drive's layer is in the map its
change is the prior, and a second drive finds nothing new there. So the new drive tests each earlier
record of its tiles directly, cell by cell, with the thresholds of `ChangeConfig`:

- **added** (new space): confirmed when its own confident points stand there above the prior's ground,
  refuted when its views see through the record's surface (the prior's points standing there);
- **removed**: confirmed when its views see through the record's contradicted voxels, refuted when they
  see a surface at their depth;
- **appearance**: confirmed when its ground looks as the prior now does (the record's drive's look:
  retrieval dropped the old ground), refuted when it looks as before.

A cell the new drive did not observe, or where the evidence goes both ways, gets no verdict.

Notation: R record cells, V views.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from priormap.changes import (
    KIND_ADDED,
    KIND_APPEARANCE,
    KIND_REMOVED,
    ChangeVerdict,
    TileChange,
    TraversalChanges,
    cells_of,
)
from priormap.mapformat import VOXEL_SIZE_M, LayerPoints
from priormap.typing import NDArrayBool, NDArrayF64, NDArrayI64
from priormap_mapbuilder.changes import (
    ChangeConfig,
    PriorPoints,
    ViewDepth,
    _around_max,
    _cell_ids,
    _cell_min_z,
    _cell_xy,
    _ground_brightness,
    _project,
    _road_ground,
    _within,
)
from priormap_mapbuilder.view_cull import PointCells

AGREE, DISAGREE, UNKNOWN = 1, -1, 0


@dataclass(frozen=True)
class EarlierRecord:
    """An earlier drive's change in one of the new drive's tiles."""

    traversal_id: str
    change: TileChange


def earlier_records(docs: Sequence[TraversalChanges], own_traversal_id: str) -> list[EarlierRecord]:
    """The records a new drive judges: every tile change of the other traversals' documents."""
    return [
        EarlierRecord(doc.traversal_id, change)
        for doc in docs
        if doc.traversal_id != own_traversal_id
        for change in doc.tiles
    ]


def view_counts(
    xyz: NDArrayF64, views: Sequence[ViewDepth], cfg: ChangeConfig
) -> tuple[NDArrayI64, NDArrayI64]:
    """Per point, the views whose depth at its pixel lies beyond it (through) and at it (confirmed)."""
    through = np.zeros(len(xyz), np.int64)
    confirmed = np.zeros(len(xyz), np.int64)
    cells = PointCells(xyz)
    for view in views:
        idx = cells.in_view(view.cam_T_city, view.intrinsics, cfg.max_depth_m)
        if not idx.size:
            continue
        hit, _, depth_at, z = _project(view, xyz[idx], cfg.max_depth_m)
        tol = cfg.margin_m + cfg.rel_margin * z
        through[idx[hit]] += depth_at > z + tol
        confirmed[idx[hit]] += np.abs(depth_at - z) <= tol
    return through, confirmed


def judge_records(
    records: Sequence[EarlierRecord],
    prior: PriorPoints,
    new: LayerPoints,
    views: Sequence[ViewDepth],
    cfg: ChangeConfig | None = None,
) -> list[ChangeVerdict]:
    """The new drive's verdict on every record (records it says nothing of are left out).

    `prior` is the prior the new drive was compared with, as a vehicle reads it (contradicted voxels
    dropped); `new` the new drive's points; `views` its depth maps.
    """
    cfg = cfg or ChangeConfig()
    if not records or not views:
        return []
    cams = np.stack([v.cam_T_city.inverse().translation for v in views])
    evidence = _Evidence(prior, new, views, cams, cfg)
    verdicts = []
    for record in records:
        change = record.change
        votes = np.zeros(len(change.cells), np.int64)
        for kind, judge in (
            (KIND_ADDED, evidence.added),
            (KIND_REMOVED, evidence.removed),
            (KIND_APPEARANCE, evidence.appearance),
        ):
            of_kind = (change.kinds & kind) != 0
            if of_kind.any():
                votes[of_kind] += judge(change.cells[of_kind], change)
        if (votes != UNKNOWN).any():
            verdicts.append(
                ChangeVerdict(
                    record.traversal_id, change.tile, change.cells[votes > 0], change.cells[votes < 0]
                )
            )
    return verdicts


class _Evidence:
    """The new drive's evidence, computed once, asked cell by cell."""

    def __init__(
        self,
        prior: PriorPoints,
        new: LayerPoints,
        views: Sequence[ViewDepth],
        cams: NDArrayF64,
        cfg: ChangeConfig,
    ) -> None:
        self.prior, self.views, self.cams, self.cfg = prior, views, cams, cfg
        self.new_xyz = new.xyz_city.astype(np.float64)
        self.new_rgb = new.rgb
        self.confident = new.confidence.astype(np.float32) >= cfg.min_confidence
        self.ground = _road_ground(prior.xyz_city, cams, cfg)
        self.floor_ids, self.floor_z = _cell_min_z(prior.xyz_city[self.ground])
        self._brightness: tuple[tuple[NDArrayI64, NDArrayF64, NDArrayF64], ...] | None = None
        self._standing: tuple[NDArrayI64, NDArrayF64, NDArrayI64] | None = None

    def _floor(self, ids: NDArrayI64) -> tuple[NDArrayBool, NDArrayF64]:
        """Per cell id, whether the prior saw ground there, and its height."""
        if not len(self.floor_ids):
            return np.zeros(len(ids), bool), np.zeros(len(ids))
        pos = np.clip(np.searchsorted(self.floor_ids, ids), 0, len(self.floor_ids) - 1)
        return self.floor_ids[pos] == ids, self.floor_z[pos]

    def added(self, cells: NDArrayI64, change: TileChange) -> NDArrayI64:
        """Votes on new space: the drive's points stand there, or its views see through the record's."""
        cfg = self.cfg
        wanted = _cell_ids(cells)
        if self._standing is None:  # every record asks the same cells of standing points
            new = self.new_xyz[self.confident]
            surface = self._above_floor(self.prior.xyz_city)
            self._standing = (
                _cell_ids(cells_of(new[self._above_floor(new)])),
                self.prior.xyz_city[surface],
                _cell_ids(cells_of(self.prior.xyz_city[surface])),
            )
        new_ids, surface_xyz, surface_ids = self._standing
        support = _count_around(new_ids, wanted)
        here = np.isin(surface_ids, wanted)
        through, confirmed = view_counts(surface_xyz[here], self.views, cfg)
        seen = (through >= cfg.min_through_views) & (confirmed == 0)
        total = _count_in(surface_ids[here], wanted)
        gone = _count_in(surface_ids[here][seen], wanted)
        refuted = (gone >= cfg.min_cell_points) & (gone >= cfg.removed_share * np.maximum(total, 1))
        return _votes(support >= cfg.min_cell_points, refuted)

    def _above_floor(self, xyz: NDArrayF64) -> NDArrayBool:
        seen, floor = self._floor(_cell_ids(cells_of(xyz)))
        standing: NDArrayBool = seen & (xyz[:, 2] >= floor + self.cfg.min_height_m)
        return standing

    def removed(self, cells: NDArrayI64, change: TileChange) -> NDArrayI64:
        """Votes on removed space: most of the record's voxels tested are seen through, or seen solid."""
        voxels = change.contradicted_voxels
        centres: NDArrayF64 = (voxels + 0.5).astype(np.float64) * VOXEL_SIZE_M
        through, confirmed = view_counts(centres, self.views, self.cfg)
        ids, wanted = _cell_ids(cells_of(centres)), _cell_ids(cells)
        gone = _count_in(ids[(through >= self.cfg.min_through_views) & (confirmed == 0)], wanted)
        solid = _count_in(ids[confirmed > 0], wanted)
        return _votes((gone > solid) & (gone > 0), (solid > gone) & (solid > 0))

    def appearance(self, cells: NDArrayI64, change: TileChange) -> NDArrayI64:
        """Votes on a new look: the drive's ground is painted as the prior's (the record's look) or not."""
        cfg = self.cfg
        if self._brightness is None:  # every record asks the same two tables
            prior = self.prior
            new_ground = _road_ground(self.new_xyz, self.cams, cfg)
            self._brightness = (
                _ground_brightness(prior.xyz_city, prior.rgb, self.ground, prior.source),
                _ground_brightness(self.new_xyz, self.new_rgb, new_ground, None),
            )
        prior_state, new_state = (self._paint(table, cells) for table in self._brightness)
        near = np.isin(_cell_ids(cells), _within(_cell_ids(cells), self.cams, cfg.appearance_range_m))
        known = near & (prior_state != UNKNOWN) & (new_state != UNKNOWN)
        return _votes(known & (prior_state == new_state), known & (prior_state != new_state))

    def _paint(self, brightness: tuple[NDArrayI64, NDArrayF64, NDArrayF64], cells: NDArrayI64) -> NDArrayI64:
        """Per cell: 1 painted (its brightest ground is paint), -1 plain (nothing bright around), else 0."""
        ids, _, rel = brightness
        wanted = _cell_ids(cells)
        if not len(ids):
            return np.zeros(len(cells), np.int64)
        pos = np.clip(np.searchsorted(ids, wanted), 0, len(ids) - 1)
        observed = ids[pos] == wanted
        painted = observed & (rel[pos] >= self.cfg.paint_contrast)
        plain = observed & (
            _around_max(ids, rel, wanted) < self.cfg.paint_contrast - self.cfg.appearance_delta
        )
        return _votes(painted, plain)


def _votes(agree: NDArrayBool, disagree: NDArrayBool) -> NDArrayI64:
    """AGREE, DISAGREE or UNKNOWN (neither, or both) per cell."""
    out: NDArrayI64 = np.where(agree & ~disagree, AGREE, np.where(disagree & ~agree, DISAGREE, UNKNOWN))
    return out


def _count_in(ids: NDArrayI64, wanted: NDArrayI64) -> NDArrayI64:
    """Per wanted cell id, how many of `ids` are it."""
    uniq, count = np.unique(ids, return_counts=True)
    if not len(uniq):
        return np.zeros(len(wanted), np.int64)
    pos = np.clip(np.searchsorted(uniq, wanted), 0, len(uniq) - 1)
    out: NDArrayI64 = np.where(uniq[pos] == wanted, count[pos], 0)
    return out


def _count_around(ids: NDArrayI64, wanted: NDArrayI64) -> NDArrayI64:
    """Per wanted cell id, how many of `ids` lie in its 3 x 3 neighbourhood."""
    x, y = _cell_xy(wanted)
    total = np.zeros(len(wanted), np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            total += _count_in(ids, _cell_ids(np.stack([x + dx, y + dy], axis=1)))
    return total
