"""Vehicle-side client of the perception service: unary and streaming inference (no torch needed)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from priormap import wire
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.transport import ClientTls, grpc_channel
from priormap.typing import NDArrayAny, NDArrayF32
from priormap.v1 import common_pb2, perception_pb2, perception_pb2_grpc
from priormap_client.maptile import channel_options, translate


@dataclass(frozen=True)
class CameraInput:
    """One camera of a frame: JPEG bytes with their calibration.

    Attributes:
        name: ring camera name.
        jpeg: the encoded image.
        intrinsics: pinhole intrinsics of the image as encoded (its width and height).
        ego_T_cam: pose of the camera in the ego frame.
    """

    name: str
    jpeg: bytes
    intrinsics: PinholeIntrinsics
    ego_T_cam: SE3


@dataclass(frozen=True)
class FrameRequest:
    """One multi-camera frame to perceive."""

    vehicle_id: str
    log_id: str
    city: str
    timestamp_ns: int
    city_T_ego: SE3
    cameras: tuple[CameraInput, ...]
    use_prior: bool = True
    score_threshold: float = 0.0

    def to_proto(self) -> perception_pb2.PerceiveRequest:
        """The request message."""
        return perception_pb2.PerceiveRequest(
            vehicle_id=self.vehicle_id,
            log_id=self.log_id,
            city=self.city,
            timestamp_ns=self.timestamp_ns,
            city_T_ego=wire.se3_to_proto(self.city_T_ego),
            cameras=[
                perception_pb2.CameraImage(
                    name=c.name,
                    jpeg=c.jpeg,
                    intrinsics=wire.intrinsics_to_proto(c.intrinsics),
                    ego_T_cam=wire.se3_to_proto(c.ego_T_cam),
                )
                for c in self.cameras
            ],
            prior_mode=perception_pb2.PRIOR_MODE_AUTO if self.use_prior else perception_pb2.PRIOR_MODE_OFF,
            score_threshold=self.score_threshold,
        )


def _array(message: common_pb2.NDArray) -> NDArrayAny:
    return np.frombuffer(message.data, dtype=np.dtype(message.dtype).newbyteorder("<")).reshape(
        tuple(message.shape)
    )


@dataclass(frozen=True, eq=False)
class Perception:
    """Outputs of one frame, in its ego frame.

    Notation: M boxes, P polylines of K points.
    """

    vehicle_id: str
    timestamp_ns: int
    center_m: NDArrayF32  # (M, 3)
    size_lwh_m: NDArrayF32  # (M, 3)
    yaw_rad: NDArrayF32  # (M,)
    velocity_mps: NDArrayF32  # (M, 3)
    score: NDArrayF32  # (M,)
    category: tuple[str, ...]
    polylines_m: NDArrayF32  # (P, K, 2)
    polyline_score: NDArrayF32  # (P,)
    polyline_label: tuple[str, ...]
    prior_used: bool
    prior_status: str
    prior_points: int
    prior_traversals: tuple[str, ...]
    timing_ms: dict[str, float]
    error_code: str = ""
    error_message: str = ""

    @classmethod
    def from_proto(cls, m: perception_pb2.PerceiveResponse) -> Perception:
        """Decode a response message."""
        d, mp = m.detections, m.map
        empty = np.zeros((0,), np.float32)
        return cls(
            vehicle_id=m.vehicle_id,
            timestamp_ns=int(m.timestamp_ns),
            center_m=_array(d.center_m) if d.center_m.dtype else empty.reshape(0, 3),
            size_lwh_m=_array(d.size_lwh_m) if d.size_lwh_m.dtype else empty.reshape(0, 3),
            yaw_rad=_array(d.yaw_rad) if d.yaw_rad.dtype else empty,
            velocity_mps=_array(d.velocity_mps) if d.velocity_mps.dtype else empty.reshape(0, 3),
            score=_array(d.score) if d.score.dtype else empty,
            category=tuple(d.category),
            polylines_m=_array(mp.points_m) if mp.points_m.dtype else empty.reshape(0, 0, 2),
            polyline_score=_array(mp.score) if mp.score.dtype else empty,
            polyline_label=tuple(mp.label),
            prior_used=m.prior.used,
            prior_status=m.prior.status,
            prior_points=int(m.prior.point_count),
            prior_traversals=tuple(m.prior.traversal_ids),
            timing_ms={
                "prior": m.timing.prior_ms,
                "queue": m.timing.queue_ms,
                "model": m.timing.model_ms,
                "total": m.timing.total_ms,
                "batch_size": float(m.timing.batch_size),
            },
            error_code=m.error_code,
            error_message=m.error_message,
        )


class PerceptionClient:
    """Typed gRPC client of the perception service, with deadlines."""

    def __init__(
        self,
        target: str,
        *,
        token: str = "",
        timeout_s: float = 60.0,
        max_message_bytes: int = 64 << 20,
        tls: ClientTls | None = None,
    ) -> None:
        self.timeout_s = timeout_s
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = grpc_channel(target, channel_options(max_message_bytes), tls)
        self._stub = perception_pb2_grpc.PerceptionServiceStub(self._channel)

    def close(self) -> None:
        """Close the channel."""
        self._channel.close()

    def __enter__(self) -> PerceptionClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def perceive(self, frame: FrameRequest, timeout_s: float | None = None) -> Perception:
        """One frame, without temporal state."""
        try:
            response = self._stub.Perceive(
                frame.to_proto(), timeout=timeout_s or self.timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc
        return Perception.from_proto(response)

    def stream(self, frames: Iterable[FrameRequest], timeout_s: float | None = None) -> Iterator[Perception]:
        """One vehicle's frames in order; yields a result (or an error result) per frame."""
        responses = self._stub.PerceiveStream(
            (f.to_proto() for f in frames), timeout=timeout_s, metadata=self._metadata
        )
        try:
            for response in responses:
                yield Perception.from_proto(response)
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def open_stream(self, timeout_s: float | None = None) -> VehicleStream:
        """A stream to which frames are sent one at a time (`send` returns that frame's result)."""
        return VehicleStream(self, timeout_s)


class VehicleStream:
    """A live PerceiveStream: `send(frame)` waits for that frame's answer; `close()` ends the stream."""

    _END: Any = object()

    def __init__(self, client: PerceptionClient, timeout_s: float | None) -> None:
        self._requests: queue.Queue[Any] = queue.Queue()
        self._responses = client.stream(iter(self._requests.get, self._END), timeout_s)
        self._lock = threading.Lock()

    def send(self, frame: FrameRequest) -> Perception:
        """Send one frame and wait for its result."""
        with self._lock:
            self._requests.put(frame)
            return next(self._responses)

    def close(self) -> None:
        """End the stream."""
        self._requests.put(self._END)
        for _ in self._responses:  # drain
            pass

    def __enter__(self) -> VehicleStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
