"""Ground truth of the evaluated samples, read through the data layer (`priormap.data.AV2Reader`).

Boxes come from `AV2Reader.boxes` (the annotations of the sample's sweep, ego frame); map elements from
`mapgt.extract_map_geometries` on the log's vector map at the sample's ego pose, then simplified and
resampled by `MapGroundTruth.from_geometries` (protocol step 2). No images or LiDAR are read.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd
from tqdm import tqdm

from priormap.data.av2_reader import AV2Reader
from priormap.data.mapgt import MapGTConfig, extract_map_geometries
from priormap.errors import NotFound
from priormap_apps.evaluation.detection import boxes_to_gt_frame
from priormap_apps.evaluation.mapping import MapEvalConfig, MapGroundTruth
from priormap_apps.evaluation.predictions_columns import SampleId


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of a set of samples.

    Attributes:
        samples: the samples, sorted.
        boxes: av2 ground-truth table (`detection.GT_COLUMNS`), or None when not read.
        map_elements: resampled map ground truth per sample, or None when not read.
    """

    samples: tuple[SampleId, ...]
    boxes: pd.DataFrame | None
    map_elements: dict[SampleId, MapGroundTruth] | None


def read_ground_truth(
    reader: AV2Reader,
    samples: Sequence[SampleId],
    boxes: bool = True,
    map_elements: bool = True,
    map_config: MapEvalConfig | None = None,
    progress: bool = False,
) -> GroundTruth:
    """Read the boxes and/or map elements of `samples`.

    Args:
        reader: the split.
        samples: (log_id, LiDAR timestamp) of each sample.
        boxes: read the annotations.
        map_elements: derive the map ground truth.
        map_config: region and resampling of the map ground truth.
        progress: show a progress bar on stderr.

    Returns:
        The ground truth.

    Raises:
        NotFound: a log is not in the split, a sample has no annotations (boxes) or no ego pose (map).
    """
    map_config = map_config or MapEvalConfig()
    gt_config = MapGTConfig(roi_x_m=map_config.roi_x_m, roi_y_m=map_config.roi_y_m)
    ordered = tuple(sorted({(str(a), int(b)) for a, b in samples}))
    box_rows = []
    elements: dict[SampleId, MapGroundTruth] = {}
    for log_id, timestamp_ns in tqdm(
        ordered, desc="ground truth", unit="sample", file=sys.stderr, disable=not progress
    ):
        if boxes:
            sample_boxes = reader.boxes(log_id, timestamp_ns)
            if sample_boxes is None:
                raise NotFound(str(reader.log_dir(log_id) / "annotations.feather"), "log has no annotations")
            box_rows.append(((log_id, timestamp_ns), sample_boxes))
        if map_elements:
            geometries = extract_map_geometries(
                reader.vector_map(log_id), reader.city_T_ego(log_id, timestamp_ns), gt_config
            )
            elements[(log_id, timestamp_ns)] = MapGroundTruth.from_geometries(geometries, map_config)
    return GroundTruth(
        samples=ordered,
        boxes=boxes_to_gt_frame(box_rows) if boxes else None,
        map_elements=elements if map_elements else None,
    )
