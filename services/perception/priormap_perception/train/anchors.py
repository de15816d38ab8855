"""Box anchors of a training run: k-means of the training split's ego-frame box centres (SparseDrive)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.splits import SampleKey
from priormap.typing import NDArrayF64
from priormap_perception.model.anchors import box_anchors_from_centres
from priormap_perception.model.config import DetectionHeadConfig

LOG = logging.getLogger(__name__)

_BOXES_ONLY = ReaderConfig(read_images=False, read_depth=False, read_map=False, read_boxes=True)


def training_box_centres(root: Path, split: str, keys: Sequence[SampleKey]) -> NDArrayF64:
    """(M, 3) ego-frame centres of every box of the samples `keys` (unannotated logs give none).

    Only the annotations and poses are read (no images, depth or map).

    Raises:
        NotFound: an annotated log lacks a sample's sweep, or a pose needed for it.
    """
    reader = AV2Reader(Path(root), split, _BOXES_ONLY)
    centres = [np.zeros((0, 3))]
    for key in keys:
        boxes = reader.boxes(key.log_id, key.timestamp_ns)
        if boxes is not None:
            centres.append(boxes.center_m)
    return np.concatenate(centres).astype(np.float64)


def training_box_anchors(
    root: Path, split: str, keys: Sequence[SampleKey], config: DetectionHeadConfig, seed: int = 0
) -> torch.Tensor:
    """(A, 11) k-means anchors of the training boxes within the detection range.

    `A = config.num_anchors`; with fewer distinct centres than anchors the rest are default anchors (see
    `box_anchors_from_centres`, which logs it).
    """
    centres = training_box_centres(root, split, keys)
    anchors = box_anchors_from_centres(centres, config.num_anchors, config.range_m, seed=seed)
    LOG.info(
        "box anchors: k-means of %d training box centres (%d samples) -> %d anchors",
        len(centres),
        len(keys),
        config.num_anchors,
    )
    return torch.from_numpy(anchors)
