"""Fleet replay: stream recorded drives to the perception service from simulated vehicles.

Each simulated vehicle holds one `PerceiveStream` and sends the frames of a log (the JPEG files as
recorded, with the log's calibration and poses) at a fixed rate. Results are collected per frame and
can be written in the evaluators' predictions format. Reading logs needs the `data` extra.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from priormap.errors import InvalidArgument
from priormap_client.perception import CameraInput, FrameRequest, Perception, PerceptionClient


def frames_of_log(
    root: Path, split: str, log_id: str, interval: int = 5, limit: int = 0, city: str | None = None
) -> list[FrameRequest]:
    """The frames of one log at `interval` (5: AV2's 10 Hz sweeps at 2 Hz), JPEG bytes as stored.

    Args:
        root: dataset root (AV2 layout).
        split: split directory.
        log_id: the log.
        interval: keep every `interval`-th LiDAR sweep.
        limit: at most this many frames (0: all).
        city: override the log's city code.
    """
    from priormap.data.av2_reader import AV2Reader, ReaderConfig
    from priormap.data.samples import RING_CAMERAS
    from priormap.data.splits import subsample

    reader = AV2Reader(root, split, ReaderConfig(read_images=False))
    calibration = reader.calibration(log_id)
    city_code = city or reader.city_name(log_id)
    stamps = subsample(reader.lidar_timestamps(log_id), interval)
    if limit:
        stamps = stamps[:limit]
    frames = []
    for ts in stamps:
        cameras = []
        for name in RING_CAMERAS:
            cameras.append(
                CameraInput(
                    name,
                    reader.image_path(log_id, name, ts).read_bytes(),
                    calibration[name].intrinsics,
                    calibration[name].ego_T_cam,
                )
            )
        frames.append(
            FrameRequest(
                vehicle_id="",
                log_id=log_id,
                city=city_code,
                timestamp_ns=int(ts),
                city_T_ego=reader.city_T_ego(log_id, ts),
                cameras=tuple(cameras),
            )
        )
    return frames


@dataclass
class VehicleRun:
    """What one simulated vehicle sent and got back."""

    vehicle_id: str
    frames: list[FrameRequest]
    results: list[Perception] = field(default_factory=list)
    latencies_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


@dataclass
class ReplayReport:
    """Totals of a replay."""

    vehicles: int
    frames: int
    errors: int
    seconds: float
    frames_per_s: float
    latency_p50_ms: float
    latency_p99_ms: float
    server_model_ms: float
    server_prior_ms: float
    server_queue_ms: float
    plumbing_ms: float
    prior_used_fraction: float
    mean_batch_size: float

    def as_dict(self) -> dict[str, float]:
        """For JSON output."""
        return {k: float(v) for k, v in self.__dict__.items()}


def _percentile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))] if ordered else 0.0


def replay(
    target: str,
    runs: Sequence[VehicleRun],
    *,
    rate_hz: float = 2.0,
    use_prior: bool = True,
    token: str = "",
    duration_s: float = 0.0,
    loop: bool = False,
    timeout_s: float = 120.0,
) -> ReplayReport:
    """Stream every vehicle's frames concurrently, each at `rate_hz`, and collect the results.

    Args:
        target: gRPC address of the perception service.
        runs: one per simulated vehicle (frames are re-labelled with its vehicle id).
        rate_hz: frames per second per vehicle (0: as fast as answers come).
        use_prior: ask for the prior map (False: camera-only).
        token: the service's inference token.
        duration_s: stop after this long (0: when the frames are done).
        loop: replay the frames again (later timestamps) until `duration_s`.
        timeout_s: deadline of each stream.
    """
    if rate_hz < 0:
        raise InvalidArgument("rate_hz", "must be >= 0")
    if loop and duration_s <= 0:
        raise InvalidArgument("duration_s", "a looping replay needs a duration")
    start = time.perf_counter()
    stop_at = start + duration_s if duration_s > 0 else float("inf")
    stream_settings = _StreamSettings(target, token, timeout_s, rate_hz, use_prior, loop, stop_at)
    threads = [
        threading.Thread(target=_drive, args=(run, stream_settings), name=f"vehicle-{run.vehicle_id}")
        for run in runs
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return _report(runs, time.perf_counter() - start)


@dataclass(frozen=True)
class _StreamSettings:
    """How every vehicle of a replay streams (the arguments of `replay`)."""

    target: str
    token: str
    timeout_s: float
    rate_hz: float
    use_prior: bool
    loop: bool
    stop_at: float


def _drive(run: VehicleRun, settings: _StreamSettings) -> None:
    """One vehicle's stream: send its frames at the rate, in laps when looping, until done or stopped."""
    with (
        PerceptionClient(settings.target, token=settings.token, timeout_s=settings.timeout_s) as client,
        client.open_stream(timeout_s=None) as stream,
    ):
        period = 1.0 / settings.rate_hz if settings.rate_hz > 0 else 0.0
        lap, next_send = 0, time.perf_counter()
        while True:
            span = (run.frames[-1].timestamp_ns - run.frames[0].timestamp_ns + 10**9) if run.frames else 0
            for frame in run.frames:
                if time.perf_counter() >= settings.stop_at:
                    return
                wait = next_send - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                next_send += period
                sent = FrameRequest(
                    run.vehicle_id,
                    frame.log_id,
                    frame.city,
                    frame.timestamp_ns + lap * span,
                    frame.city_T_ego,
                    frame.cameras,
                    settings.use_prior,
                )
                t = time.perf_counter()
                try:
                    result = stream.send(sent)
                except Exception as exc:  # a broken stream ends this vehicle; counted as an error
                    run.errors.append(f"{type(exc).__name__}: {exc}")
                    return
                run.latencies_s.append(time.perf_counter() - t)
                if result.error_code:
                    run.errors.append(f"{result.error_code}: {result.error_message}")
                run.results.append(result)
            if not settings.loop:
                return
            lap += 1


def _report(runs: Sequence[VehicleRun], seconds: float) -> ReplayReport:
    """The totals of the finished vehicles, `seconds` after the replay began."""
    results = [r for run in runs for r in run.results if not r.error_code]
    latencies = [x for run in runs for x in run.latencies_s]
    mean = statistics.fmean
    model = mean([r.timing_ms["model"] for r in results]) if results else 0.0
    prior = mean([r.timing_ms["prior"] for r in results]) if results else 0.0
    queue = mean([r.timing_ms["queue"] for r in results]) if results else 0.0
    total_client = mean(latencies) * 1e3 if latencies else 0.0
    return ReplayReport(
        vehicles=len(runs),
        frames=len(latencies),
        errors=sum(len(run.errors) for run in runs),
        seconds=seconds,
        frames_per_s=len(latencies) / seconds if seconds > 0 else 0.0,
        latency_p50_ms=_percentile(latencies, 0.5) * 1e3,
        latency_p99_ms=_percentile(latencies, 0.99) * 1e3,
        server_model_ms=model,
        server_prior_ms=prior,
        server_queue_ms=queue,
        plumbing_ms=max(0.0, total_client - model - prior - queue),
        prior_used_fraction=mean([1.0 if r.prior_used else 0.0 for r in results]) if results else 0.0,
        mean_batch_size=mean([r.timing_ms["batch_size"] for r in results]) if results else 0.0,
    )


def write_predictions(
    runs: Sequence[VehicleRun],
    directory: Path,
    *,
    model: str,
    prior: str,
    split: str,
    config: dict[str, Any] | None = None,
) -> Path:
    """The replayed results in the evaluators' predictions format (first lap of each frame only)."""
    from priormap_apps.evaluation.predictions import PredictionWriter

    writer = PredictionWriter(directory, model=model, prior=prior, config=config or {}, split=split)
    seen: set[tuple[str, int]] = set()
    for run in runs:
        for frame, result in zip(run.frames, run.results, strict=False):
            key = (frame.log_id, frame.timestamp_ns)
            if result.error_code or key in seen:
                continue
            seen.add(key)
            f64 = np.float64
            writer.add_detections(
                frame.log_id,
                frame.timestamp_ns,
                result.center_m.astype(f64),
                result.size_lwh_m.astype(f64),
                result.yaw_rad.astype(f64),
                list(result.category),
                result.score.astype(f64),
                result.velocity_mps.astype(f64),
            )
            writer.add_map(
                frame.log_id,
                frame.timestamp_ns,
                result.polylines_m.astype(f64),
                list(result.polyline_label),
                result.polyline_score.astype(f64),
            )
    return writer.close()
