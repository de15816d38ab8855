"""The model at inference: device selection, warm-up, batched forward passes with per-stream memory."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

from priormap.data.dataset import DETECTION_CLASSES
from priormap.data.samples import MAP_CLASSES
from priormap.errors import FailedPrecondition
from priormap.geometry import SE3
from priormap.retrieval import Patch
from priormap.typing import NDArrayF32
from priormap_perception.model.decode import SPARSEDRIVE, BoxDecoding, decode_detections, decode_map
from priormap_perception.model.heads.detection import FrameContext, InstanceMemory
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.prior import PriorLayout, pack_patch
from priormap_perception.serving.frames import FrameInput

log = logging.getLogger(__name__)


def select_device(name: str) -> torch.device:
    """`auto` takes CUDA when present; an explicit CUDA device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise FailedPrecondition("device", f"{name} requested but CUDA is not available")
    return device


@dataclass(frozen=True, eq=False)
class FrameResult:
    """Decoded outputs of one frame, in its ego frame."""

    center_m: NDArrayF32
    size_lwh_m: NDArrayF32
    yaw_rad: NDArrayF32
    velocity_mps: NDArrayF32
    score: NDArrayF32
    category: tuple[str, ...]
    polylines_m: NDArrayF32
    polyline_score: NDArrayF32
    polyline_label: tuple[str, ...]
    memory: InstanceMemory | None


def _row(memory: InstanceMemory, b: int) -> InstanceMemory:
    return InstanceMemory(
        memory.features[b : b + 1],
        memory.anchors[b : b + 1],
        memory.confidence[b : b + 1],
        memory.timestamps_ns[b : b + 1],
        memory.city_T_aug[b : b + 1],
    )


def _stack(memories: list[InstanceMemory | None]) -> InstanceMemory | None:
    """Rows of several streams as one batch; streams without memory get zero rows (they do not continue)."""
    template = next((m for m in memories if m is not None), None)
    if template is None:
        return None
    rows = [
        m
        if m is not None
        else InstanceMemory(
            torch.zeros_like(template.features),
            torch.zeros_like(template.anchors),
            torch.zeros_like(template.confidence),
            torch.zeros_like(template.timestamps_ns),
            torch.eye(4, dtype=template.city_T_aug.dtype, device=template.city_T_aug.device)[None],
        )
        for m in memories
    ]

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(r, name) for r in rows])

    return InstanceMemory(
        cat("features"), cat("anchors"), cat("confidence"), cat("timestamps_ns"), cat("city_T_aug")
    )


class ModelRunner:
    """Owns the model; `run` is called from one worker thread at a time (a lock enforces it)."""

    def __init__(
        self, model: PerceptionModel, device: torch.device, decoding: BoxDecoding = SPARSEDRIVE
    ) -> None:
        self.model = model.to(device).eval()
        self.device = device
        self.decoding = decoding
        self.config = model.config
        self.uses_prior = model.map_encoder is not None
        self.layout = PriorLayout.of(model.config.map_encoder)
        self._lock = threading.Lock()

    @classmethod
    def from_checkpoint(
        cls, path: str, device_name: str = "auto", decoding: BoxDecoding = SPARSEDRIVE
    ) -> ModelRunner:
        """Load a trained checkpoint (local path; nothing is downloaded)."""
        from priormap_perception.train.checkpoint import load_model

        device = select_device(device_name)
        return cls(load_model(path, device), device, decoding)

    def warm_up(self) -> float:
        """One forward pass on blank inputs (allocations, kernels); returns its seconds."""
        h, w = self.config.image_hw
        n = self.config.num_cameras
        k = np.tile(np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32), (n, 1, 1))
        pose = np.eye(4, dtype=np.float32)
        blank = FrameInput(
            "warm-up",
            "",
            "SYN",
            1,
            SE3.identity(),
            np.zeros((n, 3, h, w), np.uint8),
            k,
            np.tile(pose, (n, 1, 1)),
            False,
            0.0,
        )
        start = time.perf_counter()
        self.run([blank], [None], [None], 0.0)
        return time.perf_counter() - start

    @torch.no_grad()
    def run(
        self,
        frames: list[FrameInput],
        priors: list[Patch | None],
        memories: list[InstanceMemory | None],
        score_threshold: float,
        continues: list[bool] | None = None,
    ) -> list[FrameResult]:
        """One batched forward pass and decoding.

        Args:
            frames: validated frames.
            priors: a patch per frame (None or empty: camera-only for that row).
            memories: the stream memory of each frame (None: the stream starts here).
            score_threshold: default minimum score.
            continues: per frame, whether it continues its memory's stream (default: memory present).

        Returns:
            A result per frame, with the memory to keep for its stream.
        """
        device = self.device
        b = len(frames)
        images = torch.from_numpy(np.stack([f.images for f in frames])).to(device)  # (B, N, 3, H, W)
        intrinsics = torch.from_numpy(np.stack([f.intrinsics for f in frames])).to(device)  # (B, N, 3, 3)
        ego_T_cam = torch.from_numpy(np.stack([f.ego_T_cam for f in frames])).to(device)  # (B, N, 4, 4)
        prior_points, prior_mask = self._priors(priors)
        flags = [m is not None for m in memories] if continues is None else continues
        frame = FrameContext(
            timestamps_ns=torch.tensor([f.timestamp_ns for f in frames], dtype=torch.int64, device=device),
            city_T_ego=torch.from_numpy(np.stack([f.city_T_ego.as_matrix() for f in frames])).to(device),
            aug_T_ego=torch.eye(4, dtype=torch.float64, device=device).expand(b, 4, 4).clone(),
            continues=torch.tensor(flags, dtype=torch.bool, device=device),
        )
        inputs = ModelInputs(images, intrinsics, ego_T_cam, prior_points, prior_mask, frame)
        with self._lock:
            output = self.model(inputs, _stack(memories))
        det = decode_detections(output.detection, self.config.detection.num_output, decoding=self.decoding)
        maps = decode_map(output.mapping, self.config.mapping.num_output)
        results = []
        for i, frame_input in enumerate(frames):
            threshold = frame_input.score_threshold or score_threshold
            d, m = det[i], maps[i]
            keep = (d.score >= threshold).cpu().numpy()
            keep_map = (m.score >= threshold).cpu().numpy()
            labels = d.label.cpu().numpy()[keep]
            map_labels = m.label.cpu().numpy()[keep_map]
            results.append(
                FrameResult(
                    center_m=d.center_m.float().cpu().numpy()[keep],
                    size_lwh_m=d.size_lwh_m.float().cpu().numpy()[keep],
                    yaw_rad=d.yaw_rad.float().cpu().numpy()[keep],
                    velocity_mps=d.velocity_mps.float().cpu().numpy()[keep],
                    score=d.score.float().cpu().numpy()[keep],
                    category=tuple(DETECTION_CLASSES[int(c)] for c in labels),
                    polylines_m=m.points_m.float().cpu().numpy()[keep_map],
                    polyline_score=m.score.float().cpu().numpy()[keep_map],
                    polyline_label=tuple(MAP_CLASSES[int(c)] for c in map_labels),
                    memory=_row(output.memory, i),
                )
            )
        return results

    def _priors(self, priors: list[Patch | None]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if not self.uses_prior:
            return None, None
        packed = [pack_patch(p, self.layout) if p is not None else None for p in priors]
        width = self.layout.width
        count = max([0] + [len(p) for p in packed if p is not None])
        points = np.zeros((len(priors), max(1, count), width), np.float32)
        mask = np.zeros((len(priors), max(1, count)), bool)
        for i, p in enumerate(packed):
            if p is not None and len(p):
                points[i, : len(p)] = p
                mask[i, : len(p)] = True
        return torch.from_numpy(points).to(self.device), torch.from_numpy(mask).to(self.device)
