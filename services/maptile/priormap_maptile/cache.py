"""A thread-safe LRU of decoded arrays bounded by bytes, not entries."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable

from priormap.typing import NDArrayAny


class ByteLRU:
    """Least-recently-used cache whose capacity is a byte budget.

    An entry larger than the whole budget is not cached (the caller still gets its value).
    """

    def __init__(self, budget_bytes: int) -> None:
        if budget_bytes < 0:
            raise ValueError("budget_bytes must be >= 0")
        self.budget_bytes = budget_bytes
        self._entries: OrderedDict[Hashable, NDArrayAny] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    @property
    def nbytes(self) -> int:
        """Bytes held now."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: Hashable) -> NDArrayAny | None:
        """The cached array, refreshed as most recently used, or None."""
        with self._lock:
            value = self._entries.get(key)
            if value is None:
                self.misses += 1
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            return value

    def put(self, key: Hashable, value: NDArrayAny) -> None:
        """Insert (or replace) an entry, evicting the least recently used ones to fit the budget."""
        size = int(value.nbytes)
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= int(old.nbytes)
            if size > self.budget_bytes:
                return
            value.setflags(write=False)
            self._entries[key] = value
            self._bytes += size
            while self._bytes > self.budget_bytes:
                _, evicted = self._entries.popitem(last=False)
                self._bytes -= int(evicted.nbytes)
                self.evictions += 1

    def discard_prefix(self, first: Hashable) -> None:
        """Drop every entry whose key is a tuple starting with `first` (e.g. all columns of a layer)."""
        with self._lock:
            doomed = [k for k in self._entries if isinstance(k, tuple) and k and k[0] == first]
            for key in doomed:
                self._bytes -= int(self._entries.pop(key).nbytes)

    def clear(self) -> None:
        """Drop everything."""
        with self._lock:
            self._entries.clear()
            self._bytes = 0
