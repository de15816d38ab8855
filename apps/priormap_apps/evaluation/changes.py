"""Scoring map change detection against the synthetic world's scheduled changes.

The truth is `world.json`'s `changes`: each a region (a rectangle in the city frame), a kind, and the logs
that see it changed or original. The detections are the `TraversalChanges` committed while the world's
logs were ingested in time order. A change is **detectable** at the first log that drives near it in one
state after a log in the other state was ingested: only then does the map hold the old state.

Figures, per change kind and overall:

- tiles: precision and recall of flagged tiles (a tile is truly changed when a detectable change's region
  overlaps it);
- area, on 0.5 m cells: a flagged cell is right when it lies within one cell of a true cell, a true cell
  is found when a flagged cell lies within one cell of it;
- latency: from the first log that saw the change (detectable) to the first flag inside its region, in
  logs and in hours of world time (0 logs: flagged by the drive that saw it).

A parked-vehicle row is transient: the builder masks vehicles, so the map never holds it and a correct
map flags nothing there; its figure is the area flagged inside it (false alarms).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from priormap.changes import CHANGE_CELL_M, KIND_NAMES, TraversalChanges
from priormap.mapformat import TILE_SIZE_M

# The change kinds the map should flag, and the detector kind that answers each.
EXPECTED_KIND = {"barrier": "added", "building": "added", "divider_removed": "appearance", "parked_row": None}


@dataclass(frozen=True)
class ChangeTruth:
    """One scheduled change of the world (see the module docstring)."""

    change_id: str
    kind: str
    region_xy_m: np.ndarray  # (4, 2) corners, counter-clockwise
    logs_changed: frozenset[str]
    logs_original: frozenset[str]

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> ChangeTruth:
        """Parse one entry of `world.json`'s `changes`."""
        return cls(
            change_id=str(entry["change_id"]),
            kind=str(entry["kind"]),
            region_xy_m=np.asarray(entry["region_xy_m"], dtype=np.float64).reshape(4, 2),
            logs_changed=frozenset(entry.get("logs_changed", ())),
            logs_original=frozenset(entry.get("logs_original", ())),
        )

    def cells(self) -> set[tuple[int, int]]:
        """The 0.5 m cells whose centre lies inside the region."""
        lo = np.floor(self.region_xy_m.min(axis=0) / CHANGE_CELL_M).astype(int)
        hi = np.floor(self.region_xy_m.max(axis=0) / CHANGE_CELL_M).astype(int)
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        centres = (np.stack([xs.ravel(), ys.ravel()], axis=1) + 0.5) * CHANGE_CELL_M
        inside = _inside_convex(centres, self.region_xy_m)
        return {(int(x), int(y)) for x, y in np.stack([xs.ravel(), ys.ravel()], axis=1)[inside]}

    def tiles(self) -> set[tuple[int, int]]:
        """The 50 m tiles its cells lie in."""
        per_tile = round(TILE_SIZE_M / CHANGE_CELL_M)
        return {(x // per_tile, y // per_tile) for x, y in self.cells()}


def _inside_convex(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Points inside a convex polygon given counter-clockwise (either orientation is accepted)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    rel = points[:, None, :] - polygon[None, :, :]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    inside: np.ndarray = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return inside


@dataclass(frozen=True)
class Detectable:
    """When a change could first be flagged: the log and its start time (None: never)."""

    log_id: str | None
    time_ns: int | None


def detectable(truth: ChangeTruth, near_logs: Sequence[str], log_times: Mapping[str, int]) -> Detectable:
    """The first log (in time order) near the change whose state differs from an earlier near log's."""
    states: list[bool] = []
    for log in sorted(near_logs, key=lambda lg: log_times[lg]):
        changed = log in truth.logs_changed
        if log not in truth.logs_changed and log not in truth.logs_original:
            continue
        if states and any(s != changed for s in states):
            return Detectable(log, log_times[log])
        states.append(changed)
    return Detectable(None, None)


@dataclass
class KindScore:
    """Figures of one change kind (or of all)."""

    changes: int = 0
    detectable: int = 0
    flagged: int = 0
    true_cells: int = 0
    found_cells: int = 0
    right_kind_cells: int = 0
    latency_logs: list[int] = field(default_factory=list)
    latency_h: list[float] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Rounded figures."""
        recall = self.found_cells / self.true_cells if self.true_cells else None
        return {
            "changes": self.changes,
            "detectable": self.detectable,
            "flagged": self.flagged,
            "area_recall": None if recall is None else round(recall, 3),
            "area_recall_right_kind": round(self.right_kind_cells / self.true_cells, 3)
            if self.true_cells
            else None,
            "true_area_m2": self.true_cells * CHANGE_CELL_M**2,
            "median_latency_logs": float(np.median(self.latency_logs)) if self.latency_logs else None,
            "median_latency_h": round(float(np.median(self.latency_h)), 2) if self.latency_h else None,
        }


def _near(cells: set[tuple[int, int]], other: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The cells of `cells` within one cell (8-neighbourhood) of a cell of `other`."""
    return {
        (x, y) for x, y in cells if any((x + dx, y + dy) in other for dx in (-1, 0, 1) for dy in (-1, 0, 1))
    }


def flagged_cells(docs: Sequence[TraversalChanges]) -> dict[tuple[int, int], tuple[int, int]]:
    """Every flagged cell -> (kind bit mask over all docs, first observation's index in time order)."""
    out: dict[tuple[int, int], tuple[int, int]] = {}
    for order, doc in enumerate(sorted(docs, key=lambda d: d.observed_time_ns)):
        for change in doc.tiles:
            for (x, y), k in zip(change.cells.tolist(), change.kinds.tolist(), strict=True):
                mask, first = out.get((x, y), (0, order))
                out[(x, y)] = (mask | int(k), first)
    return out


def score_changes(
    truths: Sequence[ChangeTruth],
    docs: Sequence[TraversalChanges],
    near: Mapping[str, Sequence[str]],
    log_times: Mapping[str, int],
) -> dict[str, Any]:
    """Per kind and overall figures, tile precision/recall and false alarms (see the module docstring)."""
    ordered = sorted(docs, key=lambda d: d.observed_time_ns)
    rank = {log: i for i, log in enumerate(sorted(log_times, key=lambda lg: log_times[lg]))}
    flagged = flagged_cells(ordered)
    flagged_set = set(flagged)
    kinds: dict[str, KindScore] = {}
    true_all: set[tuple[int, int]] = set()
    per_change = []
    for truth in truths:
        score = kinds.setdefault(truth.kind, KindScore())
        score.changes += 1
        when = detectable(truth, near.get(truth.change_id, ()), log_times)
        cells = truth.cells()
        true_all |= cells
        hit = _near(cells, flagged_set)
        entry: dict[str, Any] = {
            "change_id": truth.change_id,
            "kind": truth.kind,
            "detectable_at": when.log_id,
        }
        entry["flagged_area_m2"] = len(hit) * CHANGE_CELL_M**2
        if EXPECTED_KIND[truth.kind] is not None and when.log_id is not None:
            score.detectable += 1
            score.true_cells += len(cells)
            score.found_cells += len(hit)
            bit = next(b for b, n in KIND_NAMES.items() if n == EXPECTED_KIND[truth.kind])
            right = {c for c, (m, _) in flagged.items() if m & bit}
            score.right_kind_cells += len(_near(cells, right))
            firsts = [flagged[c][1] for c in flagged if _near({c}, cells)]
            if firsts:
                score.flagged += 1
                first_doc = ordered[min(firsts)]
                score.latency_logs.append(max(0, rank.get(first_doc.traversal_id, 0) - rank[when.log_id]))
                score.latency_h.append(max(0.0, (first_doc.observed_time_ns - (when.time_ns or 0)) / 3.6e12))
        per_change.append(entry)
    false_cells = flagged_set - _near(flagged_set, true_all)
    return {
        "kinds": {k: s.to_json() for k, s in sorted(kinds.items())},
        "tiles": _tile_figures(truths, ordered, near, log_times),
        "area_precision": round(1 - len(false_cells) / len(flagged_set), 3) if flagged_set else None,
        "flagged_area_m2": len(flagged_set) * CHANGE_CELL_M**2,
        "false_area_m2": len(false_cells) * CHANGE_CELL_M**2,
        "false_area_by_kind_m2": _area_by_kind(false_cells, flagged),
        "changes": per_change,
    }


def _area_by_kind(
    cells: set[tuple[int, int]], flagged: Mapping[tuple[int, int], tuple[int, int]]
) -> dict[str, float]:
    """The area of `cells` per detector kind that flagged them (a cell flagged as two counts twice)."""
    return {
        name: sum(1 for c in cells if flagged[c][0] & bit) * CHANGE_CELL_M**2
        for bit, name in sorted(KIND_NAMES.items())
    }


def _tile_figures(
    truths: Sequence[ChangeTruth],
    docs: Sequence[TraversalChanges],
    near: Mapping[str, Sequence[str]],
    log_times: Mapping[str, int],
) -> dict[str, Any]:
    """Precision and recall of flagged tiles against the tiles of detectable changes."""
    expected: set[tuple[int, int]] = set()
    anywhere: set[tuple[int, int]] = set()
    for truth in truths:
        anywhere |= truth.tiles()
        if EXPECTED_KIND[truth.kind] and detectable(truth, near.get(truth.change_id, ()), log_times).log_id:
            expected |= truth.tiles()
    flagged = {(c.tile.tx, c.tile.ty) for d in docs for c in d.tiles}
    return {
        "flagged": len(flagged),
        "expected": len(expected),
        "precision": round(len(flagged & anywhere) / len(flagged), 3) if flagged else None,
        "recall": round(len(flagged & expected) / len(expected), 3) if expected else None,
    }


def plot_changes(truths: Sequence[ChangeTruth], docs: Sequence[TraversalChanges], path: Path) -> None:
    """A top-down picture: flagged cells coloured by kind, true regions outlined and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {1: "tab:red", 2: "tab:blue", 4: "tab:orange"}
    flagged = flagged_cells(docs)
    fig, ax = plt.subplots(figsize=_figure_size(truths, flagged), dpi=110)
    for bit, name in KIND_NAMES.items():
        xy = np.array([c for c, (m, _) in flagged.items() if m & bit], dtype=np.float64).reshape(-1, 2)
        ax.scatter(
            (xy[:, 0] + 0.5) * CHANGE_CELL_M,
            (xy[:, 1] + 0.5) * CHANGE_CELL_M,
            s=2,
            c=colours[bit],
            label=name,
        )
    for truth in truths:
        ring = np.vstack([truth.region_xy_m, truth.region_xy_m[:1]])
        ax.plot(ring[:, 0], ring[:, 1], "k-", lw=0.8)
        ax.annotate(truth.kind, truth.region_xy_m.mean(axis=0), fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, city frame)")
    ax.set_ylabel("y (m)")
    ax.set_title("changes found (dots, by kind) against the world's changes (outlines)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, markerscale=4, frameon=False)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _figure_size(truths: Sequence[ChangeTruth], flagged: Mapping[Any, Any]) -> tuple[float, float]:
    """A 10-inch-wide figure whose height follows the extent of what it shows (a street is long)."""
    cells = np.array(list(flagged), dtype=np.float64).reshape(-1, 2) * CHANGE_CELL_M
    corners = np.vstack([cells, *[t.region_xy_m for t in truths]]) if truths or len(cells) else cells
    if not len(corners):
        return 10.0, 6.0
    dx, dy = np.ptp(corners[:, 0]) + 10.0, np.ptp(corners[:, 1]) + 10.0
    return 10.0, float(np.clip(10.0 * dy / dx, 3.0, 10.0)) + 1.0
