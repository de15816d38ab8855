"""Data layer: AV2-layout drives (real AV2, synthetic world) read into typed samples; torch in `.dataset`."""

from priormap.data.augment import BevAug, BevAugConfig, ImageAug, ImageAugConfig
from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.mapgt import MapGTConfig
from priormap.data.samples import (
    MAP_CLASSES,
    RING_CAMERAS,
    Boxes3D,
    CameraFrame,
    MapPolylines,
    Sample,
    SparseDepth,
)
from priormap.data.splits import SPLITS, SampleKey, build_index, protocol_index, read_log_list, subsample

__all__ = [
    "MAP_CLASSES",
    "RING_CAMERAS",
    "SPLITS",
    "AV2Reader",
    "BevAug",
    "BevAugConfig",
    "Boxes3D",
    "CameraFrame",
    "ImageAug",
    "ImageAugConfig",
    "MapGTConfig",
    "MapPolylines",
    "ReaderConfig",
    "Sample",
    "SampleKey",
    "SparseDepth",
    "build_index",
    "protocol_index",
    "read_log_list",
    "subsample",
]
