"""Prior patches for the frames being served, from a tile cache per city.

The cache is kept fresh by differential fetches and Zenoh `tile updated` events, with a camera-only
fallback when the map-tile service is unavailable.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound, PriormapError
from priormap.mapformat import TileKey
from priormap.retrieval import Patch, PatchQuery
from priormap.transport import ClientTls
from priormap_client import MapTileClient, ServiceUnavailable, TileCache

log = logging.getLogger(__name__)

STATUS_OK = "ok"
STATUS_DISABLED = "disabled"
STATUS_NO_COVERAGE = "no_coverage"
STATUS_UNAVAILABLE = "maptile_unavailable"
STATUS_REFUSED = "refused"  # the map-tile service refused this frame's query (bad input)


@dataclass(frozen=True, eq=False)
class PriorResult:
    """The patch for one frame and how it was obtained."""

    patch: Patch | None
    status: str
    detail: str = ""
    fetch_s: float = 0.0

    @property
    def used(self) -> bool:
        """Whether the model gets prior points."""
        return self.status == STATUS_OK and self.patch is not None and self.patch.point_count > 0


@dataclass
class _CityCache:
    cache: TileCache
    centre_xy: tuple[float, float] | None = None
    updated_s: float = 0.0
    stale: bool = True
    lock: threading.Lock = field(default_factory=threading.Lock)


class PriorSource:
    """Fetches prior patches from the map-tile service through a local tile cache.

    Degraded mode: a failure to reach the service yields a camera-only answer (status
    `maptile_unavailable`) and the next attempt waits `retry_s`; it recovers by itself. A query that the
    service refuses (status `refused`) or that alone runs out of time while the service answers a probe
    costs only its own frame: no pause, no cache dropped, so one vehicle's bad input degrades no other.

    With `merge_voxel_m`, every patch is merged into voxels of that edge (weighted by the points each
    merged layer stands for) before the model reads it: the model then voxelises one point per voxel,
    whatever the number of traversals, and compacted tiles (`merged_tiles`) are read as they are stored.
    """

    def __init__(
        self,
        target: str,
        *,
        token: str = "",
        timeout_s: float = 5.0,
        retry_s: float = 2.0,
        range_m: float = 72.5,
        margin_m: float = 30.0,
        refresh_s: float = 10.0,
        columns: tuple[str, ...] = ("xyz_ego", "confidence", "rgb", "descriptor"),
        tls: ClientTls | None = None,
        merged_tiles: bool = False,
        merge_voxel_m: float = 0.0,
    ) -> None:
        self.target = target
        self.merged_tiles = merged_tiles
        self.merge_voxel_m = merge_voxel_m
        self.range_m = range_m
        self.margin_m = margin_m
        self.retry_s = retry_s
        self.refresh_s = refresh_s
        self.columns = columns
        self._client = MapTileClient(target, token=token, timeout_s=timeout_s, retries=0, tls=tls)
        self._cities: dict[str, _CityCache] = {}
        self._lock = threading.Lock()
        self._down_until = 0.0
        self._descriptor_dim: int | None = None
        self.last_error = ""

    def close(self) -> None:
        """Close the channel."""
        self._client.close()

    @property
    def available(self) -> bool:
        """False while in the retry pause after a failure."""
        return time.monotonic() >= self._down_until

    def probe(self) -> bool:
        """Whether the map-tile service answers now (readiness)."""
        try:
            self._client.map_info(timeout_s=1.0)
        except PriormapError as exc:
            self.last_error = str(exc)
            return False
        return True

    def invalidate(self, tile: TileKey) -> None:
        """A `tile updated` event: drop the tile so the next frame fetches its new version."""
        with self._lock:
            entry = self._cities.get(tile.city)
        if entry is not None:
            entry.cache.invalidate(tile)
            entry.stale = True

    def _entry(self, city: str) -> _CityCache:
        with self._lock:
            entry = self._cities.get(city)
            if entry is None:
                if self._descriptor_dim is None:
                    self._descriptor_dim = int(self._client.map_info().descriptor_dim)
                extra = tuple(c for c in ("traversal_count", "descriptor") if c in self.columns)
                columns = ("xyz_city", "confidence", "rgb", *extra)
                cache = TileCache(self._client, city, self._descriptor_dim, columns, merged=self.merged_tiles)
                entry = _CityCache(cache)
                self._cities[city] = entry
            return entry

    def fetch(self, city: str, query: PatchQuery, use_prior: bool) -> PriorResult:
        """The patch of one frame, or a camera-only result saying why not."""
        if not use_prior:
            return PriorResult(None, STATUS_DISABLED, "prior disabled by the request")
        if not self.available:
            return PriorResult(None, STATUS_UNAVAILABLE, f"retrying after: {self.last_error}")
        if self.merge_voxel_m > 0:
            query = replace(query, merge_voxel_m=self.merge_voxel_m)
        start = time.perf_counter()
        try:
            entry = self._entry(city)
            x, y = query.center_xy
            with entry.lock:
                moved = entry.centre_xy is None or max(
                    abs(x - entry.centre_xy[0]), abs(y - entry.centre_xy[1])
                ) > (self.margin_m / 2)
                due = time.monotonic() - entry.updated_s > self.refresh_s
                if moved or entry.stale or due:
                    entry.cache.update(query.city_T_ego, self.range_m + self.margin_m)
                    entry.centre_xy, entry.updated_s, entry.stale = (x, y), time.monotonic(), False
                patch = self._local_patch(entry.cache, query)
        except NotFound as exc:
            return PriorResult(None, STATUS_NO_COVERAGE, str(exc), time.perf_counter() - start)
        except (InvalidArgument, FailedPrecondition) as exc:  # this query's fault: no one else's concern
            return PriorResult(None, STATUS_REFUSED, str(exc), time.perf_counter() - start)
        except ServiceUnavailable as exc:
            if exc.field == "DEADLINE_EXCEEDED" and self.probe():  # others are answered: this query is slow
                return PriorResult(None, STATUS_UNAVAILABLE, str(exc), time.perf_counter() - start)
            return self._outage(exc, start)
        except PriormapError as exc:  # e.g. a wrong map-tile token: every frame would fail alike
            return self._outage(exc, start)
        elapsed = time.perf_counter() - start
        if patch.point_count == 0:
            return PriorResult(patch, STATUS_NO_COVERAGE, "no prior points around the ego pose", elapsed)
        return PriorResult(patch, STATUS_OK, "", elapsed)

    def _local_patch(self, cache: TileCache, query: PatchQuery) -> Patch:
        """The patch from the cache; from the service when it excludes a traversal held only merged."""
        try:
            return cache.patch(query)
        except FailedPrecondition:
            if not cache.merged:
                raise
            return self._client.get_patch(query)

    def _outage(self, exc: PriormapError, start: float) -> PriorResult:
        """The service is unreachable for everyone: pause, and rebuild the caches when it is back."""
        self.last_error = str(exc)
        self._down_until = time.monotonic() + self.retry_s
        with self._lock:
            self._cities.clear()  # versions may have moved on meanwhile
            self._descriptor_dim = None
        log.warning("map-tile service unavailable, answering camera-only: %s", exc)
        return PriorResult(None, STATUS_UNAVAILABLE, str(exc), time.perf_counter() - start)
