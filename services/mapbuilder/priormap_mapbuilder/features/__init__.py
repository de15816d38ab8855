"""Per-pixel feature backends: `dinov3`, `oracle-semantic` (synthetic classes, an upper bound) and `none`."""

from priormap_mapbuilder.features.base import FeatureBackend, FeatureMap

__all__ = ["FeatureBackend", "FeatureMap"]
