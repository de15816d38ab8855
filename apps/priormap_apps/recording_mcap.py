"""MCAP recordings of a drive for Foxglove (`priormap view --out drive.mcap`), as JSON messages.

The content of the Rerun recording (`recording.py`), in Foxglove's well-known message schemas.

Frames: `city` (fixed) -> `ego` -> `cam_<camera>` (the optical frame: x right, y down, z forward).
Topics, each message stamped with the sweep time:

    /tf                        foxglove.FrameTransform   city -> ego, ego -> every camera
    /ego_path                  foxglove.SceneUpdate      the path so far, in the city frame
    /cam/<camera>/image        foxglove.CompressedImage  the JPEG file as it is
    /cam/<camera>/calibration  foxglove.CameraCalibration
    /prior                     foxglove.PointCloud       the retrieved patch (x, y, z float32; RGB uint8)
    /truth/boxes, /pred/boxes  foxglove.SceneUpdate      cubes in the ego frame
    /truth/map, /pred/map      foxglove.SceneUpdate      map polylines in the ego frame

Foxglove recognises a message by its schema name; the JSON schemas here list the fields written.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data.samples import MAP_CLASSES
from priormap.geometry import SE3
from priormap.retrieval import Patch
from priormap.typing import NDArrayF64
from priormap_apps.recording import (
    MAP_COLOURS,
    PRED_BOX_COLOUR,
    TRUTH_BOX_COLOUR,
    BoxSet,
    DriveFrame,
    DriveRecording,
    DriveSource,
    LineSet,
)

UINT8, FLOAT32 = 1, 7  # foxglove.NumericType
LINE_STRIP = 0  # foxglove.LineType
POINT_STRIDE = 16  # x, y, z float32 + r, g, b, a uint8

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_NUMBERS = {"type": "array", "items": {"type": "number"}}


def _object(**properties: Any) -> dict[str, Any]:
    return {"type": "object", "properties": properties}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": _object(
        timestamp=_TIME,
        parent_frame_id={"type": "string"},
        child_frame_id={"type": "string"},
        translation=_VEC3,
        rotation=_QUAT,
    ),
    "foxglove.CompressedImage": _object(
        timestamp=_TIME, frame_id={"type": "string"}, data=_BYTES, format={"type": "string"}
    ),
    "foxglove.CameraCalibration": _object(
        timestamp=_TIME,
        frame_id={"type": "string"},
        width={"type": "integer"},
        height={"type": "integer"},
        distortion_model={"type": "string"},
        D=_NUMBERS,
        K=_NUMBERS,
        R=_NUMBERS,
        P=_NUMBERS,
    ),
    "foxglove.PointCloud": _object(
        timestamp=_TIME,
        frame_id={"type": "string"},
        pose=_POSE,
        point_stride={"type": "integer"},
        fields={
            "type": "array",
            "items": _object(name={"type": "string"}, offset={"type": "integer"}, type={"type": "integer"}),
        },
        data=_BYTES,
    ),
    "foxglove.SceneUpdate": _object(
        deletions={"type": "array"},
        entities={
            "type": "array",
            "items": _object(
                timestamp=_TIME,
                frame_id={"type": "string"},
                id={"type": "string"},
                lifetime=_TIME,
                frame_locked={"type": "boolean"},
                cubes={"type": "array", "items": _object(pose=_POSE, size=_VEC3, color=_COLOR)},
                lines={
                    "type": "array",
                    "items": _object(
                        type={"type": "integer"},
                        pose=_POSE,
                        thickness={"type": "number"},
                        scale_invariant={"type": "boolean"},
                        points={"type": "array", "items": _VEC3},
                        color=_COLOR,
                    ),
                },
            ),
        },
    ),
}


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec(v: Any) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(pose: SE3) -> dict[str, float]:
    qw, qx, qy, qz = pose.as_quaternion()
    return {"x": qx, "y": qy, "z": qz, "w": qw}


def _colour(rgb: tuple[int, int, int]) -> dict[str, float]:
    return {"r": rgb[0] / 255, "g": rgb[1] / 255, "b": rgb[2] / 255, "a": 1.0}


IDENTITY_POSE = {"position": _vec((0, 0, 0)), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


class _Topics:
    """One MCAP writer with a JSON channel per topic, each registered on first use."""

    def __init__(self, stream: Any) -> None:
        from mcap.writer import Writer

        self.writer: Any = Writer(stream)  # the mcap package is untyped
        self.writer.start(profile="", library="priormap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0

    def write(self, topic: str, schema: str, message: dict[str, Any], time_ns: int) -> None:
        if schema not in self._schemas:
            body = {"title": schema, **SCHEMAS[schema]}
            self._schemas[schema] = self.writer.register_schema(
                schema, "jsonschema", json.dumps(body).encode()
            )
        if topic not in self._channels:
            self._channels[topic] = self.writer.register_channel(topic, "json", self._schemas[schema])
        data = json.dumps(message, separators=(",", ":")).encode()
        self.writer.add_message(self._channels[topic], log_time=time_ns, data=data, publish_time=time_ns)
        self.messages += 1


def record_drive_mcap(source: DriveSource, out: Path) -> DriveRecording:
    """Write an MCAP recording (`out`, an `.mcap` file) of one drive."""
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = images = points = boxes = 0
    path: list[NDArrayF64] = []
    with out.open("wb") as stream:
        topics = _Topics(stream)
        for frame in source.frames():
            path.append(frame.sample.city_T_ego.translation)
            images += _write_frame(topics, frame, path)
            points += 0 if frame.patch is None else frame.patch.point_count
            boxes += 0 if frame.predicted_boxes is None else len(frame.predicted_boxes.labels)
            frames += 1
        topics.writer.finish()
    return DriveRecording(out, frames, images, points, boxes)


def _write_frame(topics: _Topics, frame: DriveFrame, path: list[NDArrayF64]) -> int:
    """All messages of one sweep; returns the images written."""
    sample, t = frame.sample, frame.sample.timestamp_ns
    _transform(topics, "city", "ego", sample.city_T_ego, t)
    trail = _lines_update("city", "ego_path", [np.asarray(path)], [(200, 200, 200)], t)
    topics.write("/ego_path", "foxglove.SceneUpdate", trail, t)
    images = _cameras(topics, frame, t)
    topics.write("/prior", "foxglove.PointCloud", _point_cloud(frame.patch, t), t)
    truth = sample.boxes
    if truth is not None:
        labels = [str(c) for c in truth.category]
        box_set = BoxSet(truth.center_m, truth.size_lwh_m, truth.yaw_rad, labels)
        topics.write("/truth/boxes", "foxglove.SceneUpdate", _cubes_update(box_set, TRUTH_BOX_COLOUR, t), t)
    if sample.map_polylines is not None:
        lines = sample.map_polylines
        truth_lines = LineSet(list(lines.points_m), [int(v) for v in lines.labels])
        topics.write("/truth/map", "foxglove.SceneUpdate", _map_update(truth_lines, t), t)
    if frame.predicted_boxes is not None:
        update = _cubes_update(frame.predicted_boxes, PRED_BOX_COLOUR, t)
        topics.write("/pred/boxes", "foxglove.SceneUpdate", update, t)
    if frame.predicted_lines is not None:
        topics.write("/pred/map", "foxglove.SceneUpdate", _map_update(frame.predicted_lines, t), t)
    return images


def _transform(topics: _Topics, parent: str, child: str, pose: SE3, t: int) -> None:
    message = {
        "timestamp": _stamp(t),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _vec(pose.translation),
        "rotation": _quat(pose),
    }
    topics.write("/tf", "foxglove.FrameTransform", message, t)


def _cameras(topics: _Topics, frame: DriveFrame, t: int) -> int:
    images = 0
    for camera in frame.sample.cameras:
        name, k = f"cam_{camera.name}", camera.intrinsics
        _transform(topics, "ego", name, camera.ego_T_cam, t)
        kk = k.K
        projection = np.c_[kk, np.zeros(3)]
        calibration = {
            "timestamp": _stamp(t),
            "frame_id": name,
            "width": int(k.width_px),
            "height": int(k.height_px),
            "distortion_model": "",
            "D": [],
            "K": kk.ravel().tolist(),
            "R": np.eye(3).ravel().tolist(),
            "P": projection.ravel().tolist(),
        }
        topics.write(f"/cam/{camera.name}/calibration", "foxglove.CameraCalibration", calibration, t)
        if camera.image_path and Path(camera.image_path).is_file():
            data = base64.b64encode(Path(camera.image_path).read_bytes()).decode()
            image = {"timestamp": _stamp(t), "frame_id": name, "data": data, "format": "jpeg"}
            topics.write(f"/cam/{camera.name}/image", "foxglove.CompressedImage", image, t)
            images += 1
    return images


def point_records(patch: Patch | None) -> bytes:
    """The patch packed as `POINT_STRIDE`-byte records: x, y, z float32 (ego frame), r, g, b, a uint8."""
    n = 0 if patch is None else patch.point_count
    packed = np.zeros(n, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    if patch is not None and n:
        packed["xyz"] = patch.columns["xyz_ego"]
        rgb = patch.columns.get("rgb")
        packed["rgba"][:, :3] = 200 if rgb is None else rgb
        packed["rgba"][:, 3] = 255
    return packed.tobytes()


def _point_cloud(patch: Patch | None, t: int) -> dict[str, Any]:
    names = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)]
    names += [("red", 12, UINT8), ("green", 13, UINT8), ("blue", 14, UINT8), ("alpha", 15, UINT8)]
    return {
        "timestamp": _stamp(t),
        "frame_id": "ego",
        "pose": IDENTITY_POSE,
        "point_stride": POINT_STRIDE,
        "fields": [{"name": n, "offset": o, "type": ty} for n, o, ty in names],
        "data": base64.b64encode(point_records(patch)).decode(),
    }


def _entity(frame_id: str, entity_id: str, t: int, **primitives: Any) -> dict[str, Any]:
    return {
        "timestamp": _stamp(t),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True,
        **primitives,
    }


def _cubes_update(boxes: BoxSet, colour: tuple[int, int, int], t: int) -> dict[str, Any]:
    cubes = []
    for center, size, yaw in zip(boxes.center_m, boxes.size_lwh_m, boxes.yaw_rad, strict=True):
        orientation = {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}
        pose = {"position": _vec(center), "orientation": orientation}
        cubes.append({"pose": pose, "size": _vec(size), "color": _colour(colour)})
    return {"deletions": [], "entities": [_entity("ego", "boxes", t, cubes=cubes)]}


def _lines_update(
    frame_id: str, entity_id: str, lines: list[NDArrayF64], colours: list[tuple[int, int, int]], t: int
) -> dict[str, Any]:
    primitives = [
        {
            "type": LINE_STRIP,
            "pose": IDENTITY_POSE,
            "thickness": 0.15,
            "scale_invariant": False,
            "points": [_vec((*p[:2], p[2] if len(p) > 2 else 0.0)) for p in np.asarray(line, np.float64)],
            "color": _colour(colour),
        }
        for line, colour in zip(lines, colours, strict=True)
    ]
    return {"deletions": [], "entities": [_entity(frame_id, entity_id, t, lines=primitives)]}


def _map_update(lines: LineSet, t: int) -> dict[str, Any]:
    colours = [MAP_COLOURS[MAP_CLASSES[label]] for label in lines.labels]
    return _lines_update("ego", "map", lines.points_m, colours, t)
