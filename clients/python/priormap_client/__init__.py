"""Vehicle-side SDK of priormap: map-tile patches with a local tile cache, perception and job calls."""

from priormap_client.errors import ServiceUnavailable
from priormap_client.maptile import CacheStats, MapTileClient, TileCache

__all__ = ["CacheStats", "MapTileClient", "ServiceUnavailable", "TileCache"]
