"""Vehicle-side SDK of priormap: map-tile patches with a local tile cache, perception and job calls.

What a vehicle runs, nothing more: it imports only the kernel (`priormap`), and neither torch, zarr nor
a web framework (checked by the import-linter contracts and `tests/clients`).
"""

from priormap_client.errors import ServiceUnavailable
from priormap_client.maptile import CacheStats, MapTileClient, TileCache

__all__ = ["CacheStats", "MapTileClient", "ServiceUnavailable", "TileCache"]
