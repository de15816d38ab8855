"""The map builder's backends by name, in one place: reconstruction (depth and poses) and features.

The interface modules (`reconstruction.base`, `features.base`) define only the protocols; the concrete
backends import them, and this module imports the concrete ones (heavy ones lazily), so no import
runs in a circle. Nothing here downloads weights: model backends take local paths.
"""

from __future__ import annotations

from pathlib import Path

from priormap.errors import InvalidArgument
from priormap_mapbuilder.features.base import FeatureBackend
from priormap_mapbuilder.reconstruction.base import ReconstructionBackend
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig

RECONSTRUCTION_BACKENDS = ("planesweep", "pi3x", "oracle")
FEATURE_BACKENDS = ("none", "oracle-semantic", "dinov3")


def make_reconstruction(
    name: str,
    *,
    device: str = "cpu",
    pi3x_weights: Path | None = None,
    planesweep: PlaneSweepConfig | None = None,
    oracle_noise_rel: float = 0.0,
) -> ReconstructionBackend:
    """Build a reconstruction backend by name.

    Args:
        name: one of `RECONSTRUCTION_BACKENDS`.
        device: torch device of model backends.
        pi3x_weights: local Pi3X weights (`model.safetensors` or its directory); required for `pi3x`.
        planesweep: plane-sweep parameters (None: the defaults).
        oracle_noise_rel: relative depth noise of the oracle backend.

    Raises:
        InvalidArgument: an unknown name or missing weights.
    """
    if name == "oracle":
        from priormap_mapbuilder.reconstruction.oracle import OracleBackend, OracleConfig

        return OracleBackend(OracleConfig(depth_noise_rel=oracle_noise_rel))
    if name == "pi3x":
        from priormap_mapbuilder.reconstruction.pi3x import Pi3XBackend

        if pi3x_weights is None:
            raise InvalidArgument(
                "pi3x_weights", "the pi3x backend needs a local weights path (nothing downloads)"
            )
        return Pi3XBackend.from_weights(pi3x_weights, device=device)
    if name == "planesweep":
        from dataclasses import replace

        from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepBackend

        return PlaneSweepBackend(replace(planesweep or PlaneSweepConfig(), device=device))
    raise InvalidArgument("backend", f"{name!r} is not one of {', '.join(RECONSTRUCTION_BACKENDS)}")


def make_features(name: str, *, device: str = "cpu", dinov3_weights: Path | None = None) -> FeatureBackend:
    """Build a feature backend by name.

    Args:
        name: one of `FEATURE_BACKENDS`.
        device: torch device of model backends.
        dinov3_weights: local directory of DINOv3 weights (Hugging Face layout); required for `dinov3`.

    Raises:
        InvalidArgument: an unknown name or missing weights.
    """
    if name == "none":
        from priormap_mapbuilder.features.none import NoFeatures

        return NoFeatures()
    if name == "oracle-semantic":
        from priormap_mapbuilder.features.oracle_semantic import OracleSemantic

        return OracleSemantic()
    if name == "dinov3":
        from priormap_mapbuilder.features.dinov3 import Dinov3Features

        if dinov3_weights is None:
            raise InvalidArgument(
                "features.weights", "dinov3 needs a local weights directory (nothing downloads)"
            )
        return Dinov3Features.from_pretrained(dinov3_weights, device=device)
    raise InvalidArgument("features", f"{name!r} is not one of {', '.join(FEATURE_BACKENDS)}")
