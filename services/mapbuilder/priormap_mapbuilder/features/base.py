"""The feature interface: a view in, a map that yields the feature of any pixel.

Backends return a `FeatureMap` sampled only at the pixels whose points survive filtering, so full-resolution
384-channel maps are never materialised.

Notation:
    N: sampled pixels.
    C: feature channels of the backend (384 for DINOv3 ViT-S/16).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32, NDArrayI64
from priormap_mapbuilder.drive import ViewFrame

FEATURE_BACKENDS = ("none", "oracle-semantic", "dinov3")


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


def make_feature_backend(name: str, weights: Path | None = None, device: str = "cpu") -> FeatureBackend:
    """Build a feature backend by name.

    Args:
        name: one of `FEATURE_BACKENDS`.
        weights: local directory of DINOv3 weights (Hugging Face layout); required for `dinov3`.
        device: torch device for model backends.

    Raises:
        InvalidArgument: unknown name or missing weights.
    """
    if name == "none":
        from priormap_mapbuilder.features.none import NoFeatures

        return NoFeatures()
    if name == "oracle-semantic":
        from priormap_mapbuilder.features.oracle_semantic import OracleSemantic

        return OracleSemantic()
    if name == "dinov3":
        from priormap_mapbuilder.features.dinov3 import Dinov3Features

        if weights is None:
            raise InvalidArgument(
                "features.weights", "dinov3 needs a local weights directory (nothing downloads)"
            )
        return Dinov3Features.from_pretrained(weights, device=device)
    raise InvalidArgument("features", f"{name!r} is not one of {', '.join(FEATURE_BACKENDS)}")
