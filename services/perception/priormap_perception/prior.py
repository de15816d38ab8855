"""Prior patches for the model: packing a `Patch` into (N, 3 + F) points, and a no-leak provider.

The training-time provider that queries an in-process map-tile service without leakage.

Column layout of a packed patch (what `MapEncoder` reads): xyz in the ego frame (3), confidence (1),
RGB / 255 (3), descriptor (D). A model with a smaller descriptor width reads the first columns it needs.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data.samples import Sample
from priormap.errors import InvalidArgument
from priormap.retrieval import Patch
from priormap.typing import NDArrayF32, NDArrayI64
from priormap_perception.model.config import ModelConfig

PRIOR_RANGE_M = 51.2 * math.sqrt(2.0) + 0.1
"""L-infinity retrieval half width that covers the +-51.2 m BEV grid at any BEV-augmentation rotation."""


def pack_patch(patch: Patch, descriptor_dim: int) -> NDArrayF32:
    """(N, 3 + 1 + 3 + descriptor_dim) float32 points of a patch (missing columns become zeros).

    Raises:
        InvalidArgument: the patch's descriptors are narrower than `descriptor_dim`.
    """
    xyz = np.asarray(patch.columns["xyz_ego"], np.float32)
    n = xyz.shape[0]
    out = np.zeros((n, 7 + descriptor_dim), np.float32)
    out[:, :3] = xyz
    if "confidence" in patch.columns:
        out[:, 3] = patch.columns["confidence"].astype(np.float32)
    if "rgb" in patch.columns:
        out[:, 4:7] = patch.columns["rgb"].astype(np.float32) / 255.0
    if descriptor_dim and "descriptor" in patch.columns:
        desc = patch.columns["descriptor"]
        if desc.shape[1] < descriptor_dim:
            raise InvalidArgument(
                "descriptor", f"patch has {desc.shape[1]}-d descriptors, model needs {descriptor_dim}"
            )
        out[:, 7:] = desc[:, :descriptor_dim].astype(np.float32)
    return out


class ServicePriorProvider:
    """`PriorProvider` for `AV2Dataset`: the patch of a sample from an in-process `MapTileService`.

    Each query names the sample's log as `current_log_id` and its timestamp as `query_time_ns`, so the
    service's exclusion rules (same log, traversals within the window) keep a log from seeing itself.
    """

    def __init__(
        self,
        service: Any,
        descriptor_dim: int,
        range_m: float = PRIOR_RANGE_M,
        city: str | None = None,
        largest_k: int = 0,
    ) -> None:
        """Wrap a service.

        Args:
            service: a `priormap_maptile.service.MapTileService`.
            descriptor_dim: descriptor columns to keep (0: geometry only).
            range_m: retrieval half width.
            city: override the samples' city code (e.g. a synthetic world's), or None.
            largest_k: keep only the k largest layers per tile (0: all layers, the default).
        """
        if largest_k < 0:
            raise InvalidArgument("largest_k", f"must be >= 0, got {largest_k}")
        self.service = service
        self.descriptor_dim = descriptor_dim
        self.range_m = range_m
        self.city = city
        self.largest_k = largest_k

    def patch(self, sample: Sample) -> Patch:
        """The retrieved patch of `sample` (its own log and adjacent traversals excluded)."""
        columns = ("xyz_ego", "confidence", "rgb") + (("descriptor",) if self.descriptor_dim else ())
        query = self.service.make_query(
            city=self.city or sample.city_name,
            city_T_ego=sample.city_T_ego,
            range_m=self.range_m,
            query_time_ns=sample.timestamp_ns,
            current_log_id=sample.log_id,
            columns=columns,
            layer_policy="largest_k" if self.largest_k else "all",
            k=self.largest_k,
        )
        patch: Patch = self.service.get_patch(query)
        return patch

    def __call__(self, sample: Sample) -> NDArrayF32:
        """(N, 7 + D) prior points of `sample` in its unaugmented ego frame."""
        return pack_patch(self.patch(sample), self.descriptor_dim)

    def by_drive(self, sample: Sample) -> tuple[NDArrayF32, NDArrayI64]:
        """The points of `__call__` and, per point, the index of the drive (traversal) it came from.

        Drives are numbered 0.. in the order they first appear in the patch; a merged patch (no layer
        records) counts as one drive.
        """
        patch = self.patch(sample)
        points = pack_patch(patch, self.descriptor_dim)
        drive = np.zeros(points.shape[0], np.int64)
        numbers: dict[str, int] = {}
        for part in patch.layers:
            number = numbers.setdefault(part.layer.traversal_id, len(numbers))
            drive[part.row_offset : part.row_offset + part.point_count] = number
        return points, drive


def prior_box_m(config: ModelConfig) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """The box of the model's frame whose prior points the map encoder reads (its voxel grid).

    Raises:
        InvalidArgument: the model has no map encoder.
    """
    if config.map_encoder is None:
        raise InvalidArgument("config", f"{config.name} has no map encoder")
    return (config.grid.x_range_m, config.grid.y_range_m, config.map_encoder.z_range_m)


def open_store_provider(
    store: str | Path, descriptor_dim: int, range_m: float = PRIOR_RANGE_M, largest_k: int = 0
) -> ServicePriorProvider:
    """A provider over a local map store directory (read-only); `largest_k` as in `ServicePriorProvider`."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    return ServicePriorProvider(
        MapTileService(MapStore(str(store), create=False)), descriptor_dim, range_m, largest_k=largest_k
    )
