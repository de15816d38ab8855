"""Annotated boxes of a drive in the city frame, for the diagnostic scripts beside this one."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from priormap.data.av2_reader import AV2Reader


def city_boxes(reader: AV2Reader, log: str) -> Iterator[tuple[np.ndarray, np.ndarray, float, str]]:
    """(centre xyz, size lwh, yaw, category) of every annotated box in every frame of the log."""
    for ts in reader.lidar_timestamps(log):
        boxes = reader.boxes(log, ts)
        if boxes is None:
            continue
        city_T_ego = reader.city_T_ego(log, ts)
        heading = float(np.arctan2(city_T_ego.rotation[1, 0], city_T_ego.rotation[0, 0]))
        centres = city_T_ego.transform_points(boxes.center_m)
        for i, category in enumerate(boxes.category):
            yield centres[i], boxes.size_lwh_m[i], float(boxes.yaw_rad[i]) + heading, category
