"""The committed map changes of one city, indexed for the catalog, retrieval and the change feed.

Built from the changes documents of the city's committed traversals (`priormap.changes`) and, like
the catalog's other indexes, replaced as a whole when one of them changes, never mutated.

A patch query uses the contradictions of the traversals it may use, decided by the same exclusion
rules as their layers (`priormap.retrieval.is_excluded`): a replay that leaves out its own drive
does not see the prior that drive's evidence changed either.
"""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from priormap.changes import (
    ConfirmedChange,
    ContradictionIndex,
    TileChange,
    TraversalChanges,
    changes_since,
    confirmed_changes,
)
from priormap.errors import InvalidArgument
from priormap.mapformat import LayerRecord, TileKey, TraversalManifest
from priormap.retrieval import PatchQuery, is_excluded
from priormap.typing import NDArrayAny, NDArrayBool


@dataclass(frozen=True)
class TileChangeState:
    """A tile's latest change: its score and when it was observed."""

    score: float
    last_changed_ns: int
    traversal_id: str


@dataclass(frozen=True, eq=False)
class CityChanges:
    """A city's changes: the documents, their contradictions, and per tile the latest change.

    Attributes:
        docs: the documents of committed traversals, by observed time then traversal id.
        contradictions: the latest contradiction time of every contradicted voxel, by tile.
        latest: per tile, its latest change.
        stamps: per contradicted tile, a digest of the commits that contradict it (it enters the tile's
            version and names the drop masks a reader caches).
        contradicting: per contradicted tile, the traversals that contradict it, each as a stand-in
            layer record (no points) that the exclusion rules judge like its layers.
        manifests: the committed manifests of the documents' traversals.
    """

    docs: tuple[TraversalChanges, ...]
    contradictions: ContradictionIndex
    latest: Mapping[TileKey, TileChangeState]
    stamps: Mapping[TileKey, str]
    contradicting: Mapping[TileKey, tuple[LayerRecord, ...]]
    manifests: Mapping[str, TraversalManifest]

    def changes(self, since_ns: int, min_score: float) -> list[tuple[TraversalChanges, TileChange]]:
        """The tile changes observed at or after `since_ns` with at least `min_score`, oldest first."""
        return changes_since(self.docs, since_ns, min_score)

    def confirmed(self, since_ns: int, min_score: float) -> list[ConfirmedChange]:
        """The confirmed parts of the changes, confirmed at or after `since_ns` (`confirmed_changes`)."""
        return confirmed_changes(self.docs, since_ns, min_score)

    def records(self, tiles: Collection[TileKey], before_ns: int) -> list[TraversalChanges]:
        """The documents with a change in `tiles`, observed before `before_ns` (0: any time), oldest first."""
        wanted = set(tiles)
        return [
            doc
            for doc in self.docs
            if (before_ns == 0 or doc.observed_time_ns < before_ns)
            and any(c.tile in wanted for c in doc.tiles)
        ]

    def contradicted_after(self, tile: TileKey, start_time_ns: int) -> bool:
        """Whether a traversal started after `start_time_ns` contradicted a voxel of the tile."""
        return tile in self.stamps and self.contradictions.latest_ns(tile) > start_time_ns

    def seen_by(self, query: PatchQuery, tiles: Collection[TileKey]) -> CityChanges:
        """The contradictions of `tiles` that the query may use: those of traversals it keeps.

        Itself when the query excludes no contradicting traversal of these tiles; else an index of
        the other documents' changes of these tiles only (its stamps differ from the full index's).
        """
        excluded = {
            r.traversal_id
            for tile in tiles
            for r in self.contradicting.get(tile, ())
            if is_excluded(r, query)
        }
        if not excluded:
            return self
        kept = [
            replace(doc, tiles=tuple(c for c in doc.tiles if c.tile in tiles))
            for doc in self.docs
            if doc.traversal_id not in excluded
        ]
        return city_changes(kept, self.manifests)


def _stand_in(doc: TraversalChanges, change: TileChange, manifest: TraversalManifest | None) -> LayerRecord:
    """A record of no points that the exclusion rules judge as the contradicting traversal's layers."""
    start = manifest.meta.start_time_ns if manifest else doc.observed_time_ns
    return LayerRecord(
        layer_id="",
        traversal_id=doc.traversal_id,
        log_id=manifest.meta.log_id if manifest else "",
        tile=change.tile,
        point_count=0,
        start_time_ns=start,
        end_time_ns=manifest.meta.end_time_ns if manifest else start,
        bbox=(0.0, 0.0, 0.0, 0.0),
        descriptor_dim=0,
    )


def city_changes(docs: Sequence[TraversalChanges], manifests: Mapping[str, TraversalManifest]) -> CityChanges:
    """Index the changes of one city's committed traversals.

    Args:
        docs: one document per committed traversal with changes.
        manifests: traversal id -> its committed manifest (its version enters the stamps, so that a
            re-ingest with other changes moves them; its log and time span, the exclusion rules').
    """
    ordered = tuple(sorted(docs, key=lambda d: (d.observed_time_ns, d.traversal_id)))
    latest: dict[TileKey, TileChangeState] = {}
    marks: dict[TileKey, list[str]] = {}
    contradicting: dict[TileKey, list[LayerRecord]] = {}
    for doc in ordered:  # oldest first: the latest change of a tile wins
        manifest = manifests.get(doc.traversal_id)
        for change in doc.tiles:
            latest[change.tile] = TileChangeState(change.score, doc.observed_time_ns, doc.traversal_id)
            if len(change.contradicted_voxels):
                marks.setdefault(change.tile, []).append(
                    f"{doc.traversal_id}@{manifest.version if manifest else ''}"
                )
                contradicting.setdefault(change.tile, []).append(_stand_in(doc, change, manifest))
    stamps = {
        tile: hashlib.blake2b("\n".join(sorted(m)).encode(), digest_size=8).hexdigest()
        for tile, m in marks.items()
    }
    by_tile = {tile: tuple(records) for tile, records in contradicting.items()}
    own = {d.traversal_id: manifests[d.traversal_id] for d in ordered if d.traversal_id in manifests}
    return CityChanges(ordered, ContradictionIndex(ordered), latest, stamps, by_tile, own)


EMPTY = city_changes((), {})


def check_change_filter(since_ns: int, min_score: float) -> None:
    """Raise InvalidArgument for a change query out of range."""
    if since_ns < 0:
        raise InvalidArgument("since", f"{since_ns} must be >= 0 (ns since the epoch)")
    if not 0.0 <= min_score <= 1.0:  # also refuses NaN
        raise InvalidArgument("min_score", f"{min_score} is outside [0, 1]")


def kept_rows(changes: CityChanges, layer: LayerRecord, xyz_city: NDArrayAny) -> NDArrayBool | None:
    """The rows of a traversal layer that no later traversal contradicted; None when all are kept.

    A merged layer is never filtered here: retrieval reads it only where no traversal contradicted
    its tile after the start of one it covers (see `Catalog.retrieval_index`).
    """
    if layer.is_merged or not changes.contradicted_after(layer.tile, layer.start_time_ns):
        return None
    dropped = changes.contradictions.dropped(layer.tile, xyz_city, layer.start_time_ns)
    return None if dropped is None else np.logical_not(dropped)
