"""Rerun recordings of a drive (`priormap view`): what the vehicle saw, the prior it read, what it found.

One `.rrd` file, one timeline (`time`, the sweep timestamps), entities in the city frame:

    world/ego                 the ego pose (a transform), with the ego path drawn in world/ego_path
    world/ego/cam/<camera>    each ring camera: its pose, pinhole and JPEG image
    world/ego/prior           the retrieved prior patch, coloured by RGB (or by descriptor)
    world/ego/truth/boxes     ground-truth boxes; world/ego/truth/map the ground-truth map polylines
    world/ego/pred/boxes      predicted boxes above a score; world/ego/pred/map predicted polylines

A person opens it with `rerun drive.rrd` and scrubs through the drive; it opens on a 3D
view that follows the ego, beside the seven cameras (`layout`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data.av2_reader import AV2Reader
from priormap.data.samples import MAP_CLASSES, RING_CAMERAS, Boxes3D, Sample
from priormap.geometry import yaw_from_quaternions
from priormap.retrieval import Patch
from priormap.typing import NDArrayF64

MAP_COLOURS = {"divider": (255, 200, 40), "boundary": (230, 60, 60), "ped_crossing": (60, 140, 255)}
TRUTH_BOX_COLOUR = (80, 220, 120)
PRED_BOX_COLOUR = (255, 120, 30)


@dataclass(frozen=True)
class DriveRecording:
    """What a recording holds.

    Attributes:
        path: the `.rrd` file.
        frames: sweeps recorded.
        images: camera images logged.
        prior_points: prior points logged over all frames.
        predicted_boxes: predicted boxes logged over all frames.
    """

    path: Path
    frames: int
    images: int
    prior_points: int
    predicted_boxes: int


PriorOf = Callable[[Sample], Patch | None]


@dataclass(frozen=True)
class BoxSet:
    """K boxes in the ego frame: (K, 3) centres, (K, 3) sizes l, w, h, (K,) yaws and K labels."""

    center_m: NDArrayF64
    size_lwh_m: NDArrayF64
    yaw_rad: NDArrayF64
    labels: list[str]


@dataclass(frozen=True)
class LineSet:
    """Map polylines in the ego frame ((P, 2) metres each) and their class indices."""

    points_m: list[NDArrayF64]
    labels: list[int]


@dataclass(frozen=True)
class DriveFrame:
    """What one sweep of a recording shows, whatever the file format."""

    sample: Sample
    patch: Patch | None
    predicted_boxes: BoxSet | None
    predicted_lines: LineSet | None


@dataclass(frozen=True)
class DriveSource:
    """What a recording shows: one drive of a dataset, the prior it read, predictions, which sweeps.

    Attributes:
        reader: the dataset, read with images off (the JPEG files are logged as they are).
        log_id: the drive.
        prior: the prior patch of a sample (e.g. from a map-tile service), or None for no prior.
        predictions: a `priormap_apps.evaluation.predictions.Predictions`, or None.
        interval: every n-th sweep.
        max_frames: at most this many sweeps (0: all).
        score_threshold: predictions below this score are left out.
    """

    reader: AV2Reader
    log_id: str
    prior: PriorOf | None = None
    predictions: Any = None
    interval: int = 1
    max_frames: int = 0
    score_threshold: float = 0.3

    def frames(self) -> Iterator[DriveFrame]:
        """The chosen sweeps with their prior and their predictions above the score threshold."""
        timestamps = self.reader.lidar_timestamps(self.log_id)[:: self.interval]
        for timestamp_ns in timestamps[: self.max_frames] if self.max_frames else timestamps:
            sample = self.reader.read_sample(self.log_id, timestamp_ns)
            patch = self.prior(sample) if self.prior is not None else None
            boxes, lines = _predictions_of(self.predictions, self.log_id, timestamp_ns, self.score_threshold)
            yield DriveFrame(sample, patch, boxes, lines)


def record_drive(source: DriveSource, out: Path) -> DriveRecording:
    """Write a Rerun recording (`out`, an `.rrd` file) of one drive."""
    import rerun as rr

    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("priormap", recording_id=source.log_id)
    rec.save(out, default_blueprint=layout())
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    path: list[NDArrayF64] = []
    frames = images = points = boxes = 0
    for frame in source.frames():
        sample = frame.sample
        rec.set_time("time", timestamp=np.datetime64(sample.timestamp_ns, "ns"))
        path.append(sample.city_T_ego.translation)
        _log_pose(rec, sample, path)
        images += _log_cameras(rec, sample)
        _log_truth(rec, sample)
        points += _log_prior(rec, frame.patch)
        boxes += _log_predictions(rec, frame)
        frames += 1
    rec.flush()
    rec.disconnect()
    return DriveRecording(out, frames, images, points, boxes)


def layout() -> Any:
    """The viewer's opening layout: the 3D scene following the ego, and a grid of the ring cameras."""
    import rerun.blueprint as rrb

    cameras = [rrb.Spatial2DView(origin=f"world/ego/cam/{name}", name=name) for name in RING_CAMERAS]
    eye = rrb.EyeControls3D(position=(-28.0, -14.0, 22.0), look_target=(12.0, 0.0, 0.0), eye_up=(0, 0, 1))
    scene = rrb.Spatial3DView(
        origin="world/ego", contents="/world/**", name="around the ego: prior, boxes, map", eye_controls=eye
    )
    return rrb.Blueprint(
        rrb.Horizontal(scene, rrb.Grid(*cameras), column_shares=[3, 2]), collapse_panels=True
    )


def _log_pose(rec: Any, sample: Sample, path: list[NDArrayF64]) -> None:
    import rerun as rr

    pose = sample.city_T_ego
    rec.log("world/ego", rr.Transform3D(translation=pose.translation, mat3x3=pose.rotation))
    rec.log("world/ego_path", rr.LineStrips3D([np.asarray(path)], colors=[(200, 200, 200)]))


def _log_cameras(rec: Any, sample: Sample) -> int:
    import rerun as rr

    logged = 0
    for camera in sample.cameras:
        entity = f"world/ego/cam/{camera.name}"
        k, pose = camera.intrinsics, camera.ego_T_cam
        rec.log(entity, rr.Transform3D(translation=pose.translation, mat3x3=pose.rotation))
        rec.log(entity, rr.Pinhole(image_from_camera=k.K, resolution=[k.width_px, k.height_px]))
        if camera.image_path and Path(camera.image_path).is_file():
            rec.log(entity, rr.EncodedImage(path=camera.image_path))
            logged += 1
    return logged


def _boxes(
    rec: Any,
    entity: str,
    center: NDArrayF64,
    size: NDArrayF64,
    yaw: NDArrayF64,
    labels: Any,
    colour: tuple[int, int, int],
) -> None:
    import rerun as rr

    half = yaw / 2
    quaternions = np.stack(
        [np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)], axis=1
    )  # xyzw
    rec.log(
        entity,
        rr.Boxes3D(
            centers=center, half_sizes=size / 2, quaternions=quaternions, labels=list(labels), colors=[colour]
        ),
    )


def _log_truth(rec: Any, sample: Sample) -> None:
    import rerun as rr

    truth: Boxes3D | None = sample.boxes
    if truth is not None:
        _boxes(
            rec,
            "world/ego/truth/boxes",
            truth.center_m,
            truth.size_lwh_m,
            truth.yaw_rad,
            truth.category,
            TRUTH_BOX_COLOUR,
        )
    if sample.map_polylines is not None:
        lines = sample.map_polylines
        rec.log("world/ego/truth/map", _strips(rr, list(lines.points_m), lines.labels))


def _strips(rr: Any, lines: list[Any], labels: Any) -> Any:
    strips = [np.c_[np.asarray(line, np.float64), np.zeros(len(line))] for line in lines]
    colours = [MAP_COLOURS[MAP_CLASSES[int(label)]] for label in labels]
    return rr.LineStrips3D(strips, colors=colours, labels=[MAP_CLASSES[int(label)] for label in labels])


def _log_prior(rec: Any, patch: Patch | None) -> int:
    import rerun as rr

    if patch is None or patch.point_count == 0:
        rec.log("world/ego/prior", rr.Clear(recursive=False))
        return 0
    xyz = patch.columns["xyz_ego"]
    colours = patch.columns.get("rgb")
    rec.log("world/ego/prior", rr.Points3D(xyz, colors=colours, radii=0.05))
    return len(xyz)


def _predictions_of(
    predictions: Any, log_id: str, timestamp_ns: int, threshold: float
) -> tuple[BoxSet | None, LineSet | None]:
    """The predicted boxes and polylines of one sweep scoring at least `threshold` (None: no such table)."""
    if predictions is None:
        return None, None
    boxes = lines = None
    frame = predictions.detections
    if frame is not None:
        rows = frame[
            (frame["log_id"] == log_id)
            & (frame["timestamp_ns"] == timestamp_ns)
            & (frame["score"] >= threshold)
        ]
        boxes = BoxSet(
            rows[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64),
            rows[["length_m", "width_m", "height_m"]].to_numpy(np.float64),
            yaw_from_quaternions(rows[["qw", "qx", "qy", "qz"]].to_numpy(np.float64)),
            [str(c) for c in rows["category"]],
        )
    elements = predictions.map_elements
    if elements is not None:
        keep = [
            i
            for i in range(len(elements))
            if elements.log_id[i] == log_id
            and elements.timestamp_ns[i] == timestamp_ns
            and elements.score[i] >= threshold
        ]
        lines = LineSet([elements.points_m[i] for i in keep], [int(elements.label[i]) for i in keep])
    return boxes, lines


def _log_predictions(rec: Any, frame: DriveFrame) -> int:
    import rerun as rr

    boxes, lines = frame.predicted_boxes, frame.predicted_lines
    if boxes is not None:
        _boxes(
            rec,
            "world/ego/pred/boxes",
            boxes.center_m,
            boxes.size_lwh_m,
            boxes.yaw_rad,
            boxes.labels,
            PRED_BOX_COLOUR,
        )
    if lines is not None:
        rec.log("world/ego/pred/map", _strips(rr, lines.points_m, lines.labels))
    return 0 if boxes is None else len(boxes.labels)
