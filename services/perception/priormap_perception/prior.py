"""Prior patches for the model: the packed layout the map encoder reads, and a no-leak provider.

The training-time provider queries an in-process map-tile service without leakage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data.samples import Sample
from priormap.errors import InvalidArgument
from priormap.retrieval import Patch, check_merge_voxel_m
from priormap.typing import NDArrayF32, NDArrayI64
from priormap_perception.model.config import MapEncoderConfig, ModelConfig

PRIOR_RANGE_M = 51.2 * math.sqrt(2.0) + 0.1
"""L-infinity retrieval half width that covers the +-51.2 m BEV grid at any BEV-augmentation rotation."""


@dataclass(frozen=True)
class PriorLayout:
    """Columns of packed prior points, the map encoder's input (one row per point).

    xyz in the ego frame (3), confidence (1), RGB / 255 (3), log(1 + traversal count) (1, only with
    `traversal_count`), descriptor (D). A model with a smaller descriptor width reads the first columns
    it needs.
    """

    descriptor_dim: int = 0
    traversal_count: bool = False

    @classmethod
    def of(cls, encoder: MapEncoderConfig | None) -> PriorLayout:
        """The layout a map encoder reads (no descriptor for the geometry-only variant)."""
        if encoder is None:
            return cls()
        return cls(encoder.descriptor_dim if encoder.use_descriptor else 0, encoder.use_traversal_count)

    @property
    def descriptor_start(self) -> int:
        """The first descriptor column."""
        return 7 + int(self.traversal_count)

    @property
    def width(self) -> int:
        """Columns in all."""
        return self.descriptor_start + self.descriptor_dim

    @property
    def query_columns(self) -> tuple[str, ...]:
        """The patch columns that fill the layout."""
        count = ("traversal_count",) if self.traversal_count else ()
        return ("xyz_ego", "confidence", "rgb", *count) + (("descriptor",) if self.descriptor_dim else ())


def pack_patch(patch: Patch, layout: PriorLayout) -> NDArrayF32:
    """(N, layout.width) float32 points of a patch (missing columns become zeros).

    Raises:
        InvalidArgument: the patch's descriptors are narrower than the layout's.
    """
    xyz = np.asarray(patch.columns["xyz_ego"], np.float32)
    out = np.zeros((xyz.shape[0], layout.width), np.float32)
    out[:, :3] = xyz
    if "confidence" in patch.columns:
        out[:, 3] = patch.columns["confidence"].astype(np.float32)
    if "rgb" in patch.columns:
        out[:, 4:7] = patch.columns["rgb"].astype(np.float32) / 255.0
    if layout.traversal_count and "traversal_count" in patch.columns:
        out[:, 7] = np.log1p(patch.columns["traversal_count"].astype(np.float32))
    dim, start = layout.descriptor_dim, layout.descriptor_start
    if dim and "descriptor" in patch.columns:
        desc = patch.columns["descriptor"]
        if desc.shape[1] < dim:
            raise InvalidArgument("descriptor", f"patch has {desc.shape[1]}-d descriptors, model needs {dim}")
        out[:, start:] = desc[:, :dim].astype(np.float32)
    return out


@dataclass(frozen=True)
class PatchOptions:
    """How each prior patch is asked for, beyond the sample's pose and exclusions.

    Attributes:
        merge_voxel_m: merge the patch into voxels of this edge (0: as stored), as the perception
            service does with `PRIORMAP_PERCEPTION_PRIOR_MERGE_VOXEL_M`.
        keep_contradicted: also return points a later drive contradicted (the stale prior; a vehicle's
            default drops them).
    """

    merge_voxel_m: float = 0.0
    keep_contradicted: bool = False

    def __post_init__(self) -> None:
        check_merge_voxel_m(self.merge_voxel_m)

    def describe(self) -> str:
        """What differs from a plain query, for provenance ("" when nothing does)."""
        parts = [f"merged into {self.merge_voxel_m:g} m voxels"] if self.merge_voxel_m else []
        return ", ".join(parts + (["contradicted points kept"] if self.keep_contradicted else []))


PLAIN_PATCH = PatchOptions()
"""A patch as stored: not merged, contradicted points dropped."""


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
        traversal_count: bool = False,
        options: PatchOptions = PLAIN_PATCH,
    ) -> None:
        """Wrap a service.

        Args:
            service: a `priormap_maptile.service.MapTileService`.
            descriptor_dim: descriptor columns to keep (0: geometry only).
            range_m: retrieval half width.
            city: override the samples' city code (e.g. a synthetic world's), or None.
            largest_k: keep only the k largest layers per tile (0: all layers, the default).
            traversal_count: pack each point's traversal count (`PriorLayout`).
            options: merging and contradicted points of every query (`PatchOptions`).
        """
        if largest_k < 0:
            raise InvalidArgument("largest_k", f"must be >= 0, got {largest_k}")
        self.options = options
        self.service = service
        self.layout = PriorLayout(descriptor_dim, traversal_count)
        self.descriptor_dim = descriptor_dim
        self.range_m = range_m
        self.city = city
        self.largest_k = largest_k

    def patch(self, sample: Sample) -> Patch:
        """The retrieved patch of `sample` (its own log and adjacent traversals excluded)."""
        query = self.service.make_query(
            city=self.city or sample.city_name,
            city_T_ego=sample.city_T_ego,
            range_m=self.range_m,
            query_time_ns=sample.timestamp_ns,
            current_log_id=sample.log_id,
            columns=self.layout.query_columns,
            layer_policy="largest_k" if self.largest_k else "all",
            k=self.largest_k,
            merge_voxel_m=self.options.merge_voxel_m,
            keep_contradicted=self.options.keep_contradicted,
        )
        patch: Patch = self.service.get_patch(query)
        return patch

    def __call__(self, sample: Sample) -> NDArrayF32:
        """(N, layout.width) prior points of `sample` in its unaugmented ego frame."""
        return pack_patch(self.patch(sample), self.layout)

    def by_drive(self, sample: Sample) -> tuple[NDArrayF32, NDArrayI64]:
        """The points of `__call__` and, per point, the index of the drive (traversal) it came from.

        Drives are numbered 0.. in the order they first appear in the patch; a merged patch (no layer
        records) counts as one drive.
        """
        patch = self.patch(sample)
        points = pack_patch(patch, self.layout)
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
    store: str | Path,
    descriptor_dim: int,
    range_m: float = PRIOR_RANGE_M,
    largest_k: int = 0,
    traversal_count: bool = False,
) -> ServicePriorProvider:
    """A provider over a local map store directory (read-only); the options as in `ServicePriorProvider`."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    service = MapTileService(MapStore(str(store), create=False))
    return ServicePriorProvider(
        service, descriptor_dim, range_m, largest_k=largest_k, traversal_count=traversal_count
    )
