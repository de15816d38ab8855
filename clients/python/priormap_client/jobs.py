"""Client of the map-builder worker: submit new drives, follow their jobs (no torch needed)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import grpc

from priormap.transport import ClientTls, grpc_channel
from priormap.v1 import mapbuilder_pb2, mapbuilder_pb2_grpc
from priormap_client.errors import ServiceUnavailable
from priormap_client.maptile import channel_options, translate

TERMINAL = frozenset(
    {mapbuilder_pb2.JOB_STATE_SUCCEEDED, mapbuilder_pb2.JOB_STATE_FAILED, mapbuilder_pb2.JOB_STATE_CANCELLED}
)


def state_name(state: mapbuilder_pb2.JobState.ValueType) -> str:
    """e.g. "succeeded"."""
    return mapbuilder_pb2.JobState.Name(state).removeprefix("JOB_STATE_").lower()


class MapBuilderClient:
    """Typed gRPC client of `priormap.v1.MapBuilderService`, with deadlines."""

    def __init__(
        self, target: str, *, token: str = "", timeout_s: float = 30.0, tls: ClientTls | None = None
    ) -> None:
        self.timeout_s = timeout_s
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = grpc_channel(target, channel_options(16 << 20), tls)
        self._stub = mapbuilder_pb2_grpc.MapBuilderServiceStub(self._channel)

    def close(self) -> None:
        """Close the channel."""
        self._channel.close()

    def __enter__(self) -> MapBuilderClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def submit(
        self,
        log_dir: str,
        *,
        reconstruction: str = "",
        features: str = "",
        max_frames: int = 0,
        frame_stride: int = 0,
        cameras: Sequence[str] = (),
    ) -> mapbuilder_pb2.Job:
        """Queue a drive for map building; returns the job (an identical active job is returned as is)."""
        options = mapbuilder_pb2.IngestOptions(
            reconstruction=reconstruction,
            features=features,
            max_frames=max_frames,
            frame_stride=frame_stride,
            cameras=list(cameras),
        )
        request = mapbuilder_pb2.SubmitTraversalRequest(log_dir=log_dir, options=options)
        try:
            return self._stub.SubmitTraversal(request, timeout=self.timeout_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def get(self, job_id: str) -> mapbuilder_pb2.Job:
        """The job's current record."""
        try:
            return self._stub.GetJob(
                mapbuilder_pb2.GetJobRequest(job_id=job_id), timeout=self.timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def list_jobs(
        self, state: mapbuilder_pb2.JobState.ValueType = mapbuilder_pb2.JOB_STATE_UNSPECIFIED
    ) -> list[mapbuilder_pb2.Job]:
        """Jobs, optionally in one state."""
        try:
            response = self._stub.ListJobs(
                mapbuilder_pb2.ListJobsRequest(state=state), timeout=self.timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc
        return list(response.jobs)

    def cancel(self, job_id: str) -> mapbuilder_pb2.Job:
        """Cancel a pending or running job."""
        try:
            return self._stub.CancelJob(
                mapbuilder_pb2.CancelJobRequest(job_id=job_id),
                timeout=self.timeout_s,
                metadata=self._metadata,
            )
        except grpc.RpcError as exc:
            raise translate(exc) from exc

    def wait(
        self,
        job_ids: Sequence[str],
        timeout_s: float,
        poll_s: float = 0.5,
        on_update: Callable[[list[mapbuilder_pb2.Job]], None] | None = None,
    ) -> list[mapbuilder_pb2.Job]:
        """Poll until every job is finished (succeeded, failed or cancelled) or the timeout passes.

        Raises:
            ServiceUnavailable: the timeout passed first (field DEADLINE_EXCEEDED).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            jobs = [self.get(j) for j in job_ids]
            if on_update is not None:
                on_update(jobs)
            if all(j.state in TERMINAL for j in jobs):
                return jobs
            if time.monotonic() > deadline:
                raise ServiceUnavailable("DEADLINE_EXCEEDED", f"jobs not finished after {timeout_s:.0f} s")
            time.sleep(poll_s)
