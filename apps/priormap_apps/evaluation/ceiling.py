"""The detection score a camera rig allows: the truth, moved along each ray by a monocular range error.

A camera that places an object by where it meets the ground (or by its apparent size) is off by a few
pixels at most, but a pixel is more metres the farther the object: at range r, a camera of focal length
f px mounted h m above the ground maps one pixel of ground contact to r² / (f h) m of range. Boxes equal
to the ground truth except for that error (Gaussian, `pixel_error` px), scored higher the nearer they
are, bound from above what a detector with that image precision can reach on the same samples: class,
size, yaw and recall are perfect, so only the range error costs AP.

Each box is seen by the ring camera whose optical axis points nearest to it in the ground plane, with
that camera's intrinsics as the model sees them (resized and cropped to the model's input size, as in
evaluation) and its mounting height.

`ranked_by_truth` asks the other half of the question of a run: its own boxes, each scored by how close
it lies to a true box of its class, show what a perfect ranking of what it already places would reach,
so that what is lost to the scores and what is lost to the boxes can be told apart.

Notation: M boxes of a sample, C ring cameras.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from priormap.data.augment import ImageAugConfig, augment_camera, draw_image_aug
from priormap.data.av2_reader import AV2Reader, CameraCalibration
from priormap.data.samples import Boxes3D, CameraFrame
from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF64
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_detections import boxes_frame


@dataclass(frozen=True)
class Rig:
    """The ring cameras of a log, as the model sees them.

    Attributes:
        centres_xy: (C, 2) camera centres in the ego frame, m.
        axes_xy: (C, 2) unit optical axes projected on the ground plane.
        focal_px: (C,) vertical focal length at the model's input size.
        heights_m: (C,) camera heights above the ego origin (the ground).
    """

    centres_xy: NDArrayF64
    axes_xy: NDArrayF64
    focal_px: NDArrayF64
    heights_m: NDArrayF64

    def viewing(self, xy: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
        """(M,) index of the camera that sees each point (nearest axis) and its range from that camera."""
        rays = xy[:, None, :] - self.centres_xy[None]  # (M, C, 2)
        ranges = np.linalg.norm(rays, axis=-1)  # (M, C)
        cosines = (rays * self.axes_xy[None]).sum(-1) / np.maximum(ranges, 1e-9)
        camera = cosines.argmax(axis=1)
        return camera, ranges[np.arange(len(xy)), camera]


def rig_of(calibration: dict[str, CameraCalibration], image_hw: tuple[int, int]) -> Rig:
    """The rig of a log's calibration at the model's input size (`image_hw`: height, width)."""
    config = ImageAugConfig(width_px=image_hw[1], height_px=image_hw[0])
    centres, axes, focal, heights = [], [], [], []
    for name, calib in calibration.items():
        frame = CameraFrame(name, 0, None, calib.intrinsics, calib.ego_T_cam)
        seen = augment_camera(frame, draw_image_aug(calib.intrinsics, config)).intrinsics
        axis = calib.ego_T_cam.rotation[:2, 2]  # the camera's +z (optical axis) in the ego frame
        centres.append(calib.ego_T_cam.translation[:2])
        axes.append(axis / max(float(np.linalg.norm(axis)), 1e-9))
        focal.append(seen.fy_px)
        heights.append(calib.ego_T_cam.translation[2])
    return Rig(np.array(centres), np.array(axes), np.array(focal), np.array(heights))


def range_sigma_m(
    range_m: NDArrayF64, focal_px: NDArrayF64, height_m: NDArrayF64, pixel_error: float
) -> NDArrayF64:
    """(M,) range error of `pixel_error` px of ground contact at `range_m`: r² e / (f h)."""
    return range_m**2 * pixel_error / (focal_px * np.maximum(height_m, 0.1))


def ceiling_detections(
    reader: AV2Reader,
    samples: Sequence[SampleId],
    image_hw: tuple[int, int],
    pixel_error: float,
    seed: int = 0,
) -> pd.DataFrame:
    """The evaluated ground-truth boxes of `samples` (those with LiDAR points), moved along their rays.

    Args:
        reader: the split holding the annotations and calibration.
        samples: (log_id, LiDAR timestamp) of each sample.
        image_hw: the model's input image size.
        pixel_error: standard deviation of the ground-contact error, px (0: the truth itself).
        seed: of the errors.

    Returns:
        A detections table (`predictions_detections`), score 1 / (1 + range).

    Raises:
        InvalidArgument: a negative pixel error.
        NotFound: a sample without annotations.
    """
    if not np.isfinite(pixel_error) or pixel_error < 0:
        raise InvalidArgument("pixel_error", f"must be >= 0, got {pixel_error}")
    rng = np.random.default_rng(seed)
    rigs: dict[str, Rig] = {}
    frames = []
    for log_id, timestamp_ns in sorted(samples):
        boxes = reader.boxes(log_id, timestamp_ns)
        if boxes is None:
            raise NotFound(str(reader.log_dir(log_id) / "annotations.feather"), "log has no annotations")
        if log_id not in rigs:
            rigs[log_id] = rig_of(reader.calibration(log_id), image_hw)
        frame = boxes_frame(log_id, timestamp_ns, boxes)[boxes.num_interior_pts > 0]  # the evaluated ones
        frames.append(_moved(frame, rigs[log_id], pixel_error, rng))
    return pd.concat(frames, ignore_index=True) if frames else boxes_frame("", 0, Boxes3D.empty())


def _moved(frame: pd.DataFrame, rig: Rig, pixel_error: float, rng: np.random.Generator) -> pd.DataFrame:
    """`frame`'s boxes moved along their camera's ray by a drawn range error, scored by range."""
    xy = frame[["tx_m", "ty_m"]].to_numpy(np.float64)
    camera, ranges = rig.viewing(xy)
    sigma = range_sigma_m(ranges, rig.focal_px[camera], rig.heights_m[camera], pixel_error)
    error = rng.standard_normal(len(xy)) * sigma
    scale = np.maximum(ranges + error, 0.0) / np.maximum(ranges, 1e-9)
    moved = rig.centres_xy[camera] + (xy - rig.centres_xy[camera]) * scale[:, None]
    out = frame.reset_index(drop=True)
    out["tx_m"], out["ty_m"] = moved[:, 0], moved[:, 1]
    out["score"] = 1.0 / (1.0 + ranges)
    return out


def ranked_by_truth(detections: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """`detections` rescored 1 / (1 + d), d the BEV distance to the nearest truth box of its sample and class.

    A box with no truth of its class in its sample scores 0. Nothing else of a box changes.

    Args:
        detections: a detections table (`predictions_detections`).
        truth: the evaluated truth of the same samples (`ceiling_detections` at 0 px).
    """
    distance = np.full(len(detections), np.inf)
    keys = ["log_id", "timestamp_ns", "category"]
    true_xy = {k: g[["tx_m", "ty_m"]].to_numpy(np.float64) for k, g in truth.groupby(keys)}
    positions = detections.reset_index(drop=True)
    for key, rows in positions.groupby(keys).indices.items():
        xy = true_xy.get(key)
        if xy is not None:
            own = positions.loc[rows, ["tx_m", "ty_m"]].to_numpy(np.float64)
            distance[rows] = np.linalg.norm(own[:, None, :] - xy[None, :, :], axis=-1).min(axis=1)
    out = positions.copy()
    out["score"] = 1.0 / (1.0 + distance)
    return out
