"""`oracle-semantic` features: the synthetic world's semantic class of each pixel as a one-hot descriptor.

An upper bound on what image features can tell the map (labelled as such): class k of `world.json`'s
table becomes unit vector e_k of a 64-d descriptor, so a voxel's mean descriptor is its class histogram.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from priormap.errors import InvalidArgument, NotFound
from priormap.mapformat import DEFAULT_DESCRIPTOR_DIM
from priormap.typing import NDArrayF32, NDArrayI64, NDArrayU8
from priormap_mapbuilder.drive import ViewFrame
from priormap_mapbuilder.features.base import FeatureMap


@dataclass(frozen=True, eq=False)
class _ClassMap:
    classes: NDArrayU8  # (H, W)
    dim: int

    def sample(self, rows: NDArrayI64, cols: NDArrayI64) -> NDArrayF32:
        out = np.zeros((rows.shape[0], self.dim), dtype=np.float32)
        out[np.arange(rows.shape[0]), self.classes[rows, cols].astype(np.int64)] = 1.0
        return out


class OracleSemantic:
    """One-hot synthetic semantic classes (needs `synthetic/semantic/<cam>/<ts>.png`)."""

    name = "oracle-semantic"

    def __init__(self, dim: int = DEFAULT_DESCRIPTOR_DIM) -> None:
        self.dim = dim

    def extract(self, view: ViewFrame) -> FeatureMap | None:
        """Read the view's class image."""
        path = view.log_dir / "synthetic" / "semantic" / view.camera / f"{view.timestamp_ns}.png"
        if not path.is_file():
            raise NotFound(str(path), "no synthetic semantic image (oracle-semantic needs a synthetic world)")
        try:
            with Image.open(path) as image:
                classes = np.asarray(image, dtype=np.uint8)
        except (OSError, ValueError) as exc:
            raise InvalidArgument(str(path), f"cannot decode semantic PNG: {exc}") from exc
        if classes.shape != view.size_hw or int(classes.max(initial=0)) >= self.dim:
            raise InvalidArgument(str(path), f"expected {view.size_hw} class ids below {self.dim}")
        return _ClassMap(classes, self.dim)
