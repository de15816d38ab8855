"""The life of a layer's data after its last reference: retired, then deleted by garbage collection.

Orphaned changes documents (`MapStore.put_changes`) are collected the same way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable

from priormap_maptile.cache import ByteLRU
from priormap_maptile.store import MapStore

log = logging.getLogger(__name__)


def delete_layer_data(store: MapStore, layer_id: str) -> None:
    """Delete an uncommitted layer's data; what fails is left to garbage collection."""
    try:
        store.delete_layer(layer_id)
    except Exception:  # unreferenced data is removed later by garbage_collect
        log.warning("could not delete layer %s; garbage collection will", layer_id)


def retire_layers(store: MapStore, cache: ByteLRU, layer_ids: Iterable[str]) -> None:
    """Layers no manifest names any more: drop them from the cache, keep their data for readers.

    A read may have chosen them just before the change; `garbage_collect` deletes them once the
    grace period has passed since now.
    """
    now_ns = time.time_ns()
    for layer_id in layer_ids:
        cache.discard_prefix(layer_id)
        try:
            store.mark_layer_retired(layer_id, now_ns)
        except Exception:  # garbage collection then counts from the layer's creation
            log.warning("could not mark layer %s retired", layer_id)


def garbage_collect(store: MapStore, referenced: set[str], grace_s: float) -> list[str]:
    """Delete the store's layers outside `referenced`, `grace_s` after their last use; returns their ids.

    A layer's age counts from its creation, or from its retirement when a commit replaced it or a
    delete removed it: younger layers may belong to a writer on another replica that has not
    committed yet, or be read by a request that chose them before the change.
    """
    now_ns = time.time_ns()
    removed = []
    for layer_id in store.list_layer_ids():
        if layer_id in referenced:
            continue
        attrs = store.layer_attributes(layer_id) or {}
        last_used = max(int(attrs.get("created_time_ns", 0)), int(attrs.get("retired_time_ns", 0)))
        if now_ns - last_used >= grace_s * 1e9:
            store.delete_layer(layer_id)
            removed.append(layer_id)
    return removed


def collect_orphan_changes(store: MapStore, committed: set[str], grace_s: float) -> list[str]:
    """Delete changes documents no committed manifest names, `grace_s` after they were written.

    They are left by commits that failed after writing their changes, or by deletes that could not
    remove them; a younger one may belong to a commit on another replica that is being written.
    """
    now_ns = time.time_ns()
    removed = []
    for traversal_id in store.list_changes():
        if traversal_id in committed:
            continue
        written = store.changes_written_ns(traversal_id)
        if written is not None and now_ns - written >= grace_s * 1e9:
            store.delete_changes(traversal_id)
            removed.append(traversal_id)
    return removed
