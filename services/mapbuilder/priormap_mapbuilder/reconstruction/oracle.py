"""`oracle` backend: the synthetic world's ground-truth depth with configurable noise (tests, upper bounds).

Labelled as an oracle wherever it is used: a map built with it is not a vision-only map.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from PIL import Image

from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF32
from priormap_mapbuilder.drive import Chunk, ViewFrame
from priormap_mapbuilder.reconstruction.base import Reconstruction, backproject, dataset_poses


@dataclass(frozen=True)
class OracleConfig:
    """Noise model of the oracle.

    Attributes:
        depth_noise_rel: standard deviation of multiplicative Gaussian depth noise.
        scale: the backend reports points and pose translations divided by this (an unknown-scale
            reconstruction, to exercise the metric alignment); 1 = metric.
        seed: noise seed (the noise of a view also depends on its camera and timestamp).
    """

    depth_noise_rel: float = 0.0
    scale: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.depth_noise_rel < 0 or self.scale <= 0:
            raise InvalidArgument("oracle", "depth_noise_rel must be >= 0 and scale > 0")


def read_synthetic_depth(view: ViewFrame) -> NDArrayF32:
    """(H, W) ground-truth depth in metres of a synthetic-world view (0 where none)."""
    path = view.log_dir / "synthetic" / "depth" / view.camera / f"{view.timestamp_ns}.png"
    if not path.is_file():
        raise NotFound(str(path), "no synthetic depth (the oracle backend needs a synthetic world)")
    try:
        with Image.open(path) as image:
            depth_mm = np.asarray(image, dtype=np.uint16)
    except (OSError, ValueError) as exc:
        raise InvalidArgument(str(path), f"cannot decode depth PNG: {exc}") from exc
    if depth_mm.shape != view.size_hw:
        raise InvalidArgument(str(path), f"depth is {depth_mm.shape}, the image {view.size_hw}")
    depth: NDArrayF32 = depth_mm.astype(np.float32) / 1000.0
    return depth


class OracleBackend:
    """Ground-truth depth (optionally noisy or unscaled) and dataset poses; confidence 1 where valid."""

    name = "oracle"

    def __init__(self, config: OracleConfig | None = None) -> None:
        self.config = config or OracleConfig()

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        """Read each view's ground-truth depth and back-project it."""
        cfg = self.config
        points, confs = [], []
        for view in chunk.views:
            depth = read_synthetic_depth(view)
            valid = depth > 0
            if cfg.depth_noise_rel > 0:
                key = zlib.crc32(f"{cfg.seed}/{view.camera}/{view.timestamp_ns}".encode())
                rng = np.random.default_rng(key)
                noise = rng.normal(0.0, cfg.depth_noise_rel, depth.shape).astype(np.float32)
                depth = depth * np.clip(1.0 + noise, 0.05, None)
            points.append(backproject(depth, view.intrinsics) / np.float32(cfg.scale))
            confs.append(valid.astype(np.float32))
        poses = dataset_poses(chunk)
        poses[:, :3, 3] /= cfg.scale
        return Reconstruction(tuple(points), tuple(confs), poses)
