"""The perception service object: prior fetch, batched inference and per-vehicle stream state."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from priormap.errors import InvalidArgument
from priormap.retrieval import Patch, PatchQuery
from priormap.v1 import perception_pb2
from priormap_perception.model.heads.detection import InstanceMemory
from priormap_perception.serving.batcher import DynamicBatcher
from priormap_perception.serving.frames import FrameInput, frame_from_request
from priormap_perception.serving.metrics import Metrics
from priormap_perception.serving.priors import STATUS_DISABLED, PriorResult, PriorSource
from priormap_perception.serving.runner import FrameResult, ModelRunner
from priormap_perception.serving.settings import PerceptionSettings


@dataclass
class StreamState:
    """What one vehicle's stream carries between frames."""

    vehicle_id: str = ""
    memory: InstanceMemory | None = None
    last_timestamp_ns: int = 0


@dataclass(frozen=True)
class _Job:
    frame: FrameInput
    prior: Patch | None
    memory: InstanceMemory | None
    continues: bool


@dataclass(frozen=True, eq=False)
class Answer:
    """A frame's outputs with how they were made."""

    frame: FrameInput
    result: FrameResult
    prior: PriorResult
    queue_s: float
    model_s: float
    total_s: float
    batch_size: int = 1


class PerceptionService:
    """Holds the model runner, the prior source and the batcher; transports call `perceive`."""

    def __init__(
        self, runner: ModelRunner, priors: PriorSource | None, settings: PerceptionSettings, metrics: Metrics
    ) -> None:
        self.runner = runner
        self.priors = priors
        self.settings = settings
        self.metrics = metrics
        self._decoder = ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode")
        self.batcher: DynamicBatcher[_Job, tuple[FrameResult, int, float]] = DynamicBatcher(
            self._run_batch,
            settings.max_batch,
            settings.batch_timeout_ms / 1000.0,
            on_batch=self._observe_batch,
        )

    def _observe_batch(self, size: int, seconds: float) -> None:
        self.metrics.batch_size.observe(size)
        self.metrics.latency.labels("model").observe(seconds)

    def start(self) -> None:
        """Start batching (on the running loop)."""
        self.batcher.start()

    async def stop(self) -> None:
        """Stop batching and decoding."""
        await self.batcher.stop()
        self._decoder.shutdown(wait=False, cancel_futures=True)

    def _run_batch(self, jobs: Sequence[_Job]) -> list[tuple[FrameResult, int, float]]:
        start = time.perf_counter()
        results = self.runner.run(
            [j.frame for j in jobs],
            [j.prior for j in jobs],
            [j.memory for j in jobs],
            self.settings.score_threshold,
            [j.continues for j in jobs],
        )
        elapsed = time.perf_counter() - start
        return [(r, len(jobs), elapsed) for r in results]

    def decode_now(self, request: perception_pb2.PerceiveRequest) -> FrameInput:
        """Validate and decode a request in the calling thread (raises InvalidArgument naming the field)."""
        config = self.runner.config
        return frame_from_request(
            request, config.image_hw, config.num_cameras, self.settings.max_image_pixels
        )

    async def decode(self, request: perception_pb2.PerceiveRequest) -> FrameInput:
        """`decode_now` in the decode pool: off the event loop, at most `decode_threads` frames at once."""
        return await asyncio.get_running_loop().run_in_executor(self._decoder, self.decode_now, request)

    def _prior(self, frame: FrameInput) -> PriorResult:
        if not self.runner.uses_prior:
            return PriorResult(None, STATUS_DISABLED, "the model has no prior branch")
        if self.priors is None:
            return PriorResult(None, STATUS_DISABLED, "no map-tile service configured")
        query = PatchQuery(
            city=frame.city,
            city_T_ego=frame.city_T_ego,
            range_m=self.settings.prior_range_m,
            query_time_ns=frame.timestamp_ns,
            current_log_id=frame.log_id,
            columns=self.runner.layout.query_columns,
        )
        return self.priors.fetch(frame.city, query, frame.use_prior)

    async def perceive(self, frame: FrameInput, stream: StreamState | None = None) -> Answer:
        """Run one frame; with a stream, its temporal memory is used and updated.

        Raises:
            InvalidArgument: the frame is older than the stream's last frame (the stream is unchanged).
        """
        start = time.perf_counter()
        memory, continues = None, False
        if stream is not None:
            if stream.last_timestamp_ns and frame.timestamp_ns <= stream.last_timestamp_ns:
                raise InvalidArgument(
                    "timestamp_ns",
                    f"frame at {frame.timestamp_ns} is not after the stream's "
                    f"last frame at {stream.last_timestamp_ns} (out of order)",
                )
            gap_s = (frame.timestamp_ns - stream.last_timestamp_ns) * 1e-9
            if stream.memory is not None and gap_s <= self.settings.stream_gap_s:
                memory, continues = stream.memory, True
        prior = await asyncio.to_thread(self._prior, frame)
        self.metrics.prior.labels(prior.status).inc()
        self.metrics.latency.labels("prior").observe(prior.fetch_s)
        (result, batch_size, model_s), queue_s = await self.batcher.submit(
            _Job(frame, prior.patch if prior.used else None, memory, continues)
        )
        if stream is not None:
            stream.memory = result.memory
            stream.last_timestamp_ns = frame.timestamp_ns
        total = time.perf_counter() - start
        self.metrics.latency.labels("total").observe(total)
        self.metrics.latency.labels("queue").observe(queue_s)
        return Answer(frame, result, prior, queue_s, model_s, total, batch_size)
