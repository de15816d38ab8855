"""Reconstruction backends: posed, calibrated views in; per-pixel local points and confidences out."""

from priormap_mapbuilder.reconstruction.base import Reconstruction, ReconstructionBackend, backproject

__all__ = ["Reconstruction", "ReconstructionBackend", "backproject"]
