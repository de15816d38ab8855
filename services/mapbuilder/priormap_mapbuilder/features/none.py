"""`none` features: geometry and RGB only (descriptors are written as zeros of the map's width)."""

from __future__ import annotations

from priormap_mapbuilder.drive import ViewFrame
from priormap_mapbuilder.features.base import FeatureMap


class NoFeatures:
    """No per-pixel features."""

    name = "none"
    dim = 0

    def extract(self, view: ViewFrame) -> FeatureMap | None:
        """Always None."""
        return None
