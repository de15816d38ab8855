"""The feature interface: a view in, a map that yields the feature of any pixel.

Backends return a `FeatureMap` sampled only at the pixels whose points survive filtering, so full-resolution
384-channel maps are never materialised.

Notation:
    N: sampled pixels.
    C: feature channels of the backend (384 for DINOv3 ViT-S/16).
"""

from __future__ import annotations

from typing import Protocol

from priormap.typing import NDArrayF32, NDArrayI64
from priormap_mapbuilder.drive import ViewFrame


class FeatureMap(Protocol):
    """Features of one view."""

    def sample(self, rows: NDArrayI64, cols: NDArrayI64) -> NDArrayF32:
        """(N, C) float32 features of pixels (rows, cols)."""
        ...


class FeatureBackend(Protocol):
    """A per-pixel feature extractor."""

    name: str
    dim: int  # C; 0 for geometry-only

    def extract(self, view: ViewFrame) -> FeatureMap | None:
        """The feature map of a view (None for a geometry-only backend)."""
        ...
