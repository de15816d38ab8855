"""`pi3x` backend: an adapter to the official Pi3X implementation (the `pi3` package of yyfz/Pi3).

Install (not on PyPI; the code is BSD-3, the **weights are CC BY-NC 4.0, non-commercial only**):
`pip install --no-deps git+https://github.com/yyfz/Pi3` (or a checkout: `pip install --no-deps -e Pi3`),
download `model.safetensors` of `yyfz233/Pi3X` yourself and pass its path (`--pi3x-weights`). Nothing
downloads at run time.

Contract (reference/pi3x_dinov3.md §1.4-1.5): `imgs` (B, N, 3, H, W) in [0, 1] with H, W multiples of 14;
optional `intrinsics` (B, N, 3, 3) in pixels of the resized images and `poses` (B, N, 4, 4) camera-to-world
OpenCV; outputs `local_points` (B, N, H, W, 3), `conf` logits (B, N, H, W, 1) and `camera_poses`
(B, N, 4, 4). All views of a chunk are resized to one size (aspect of the first view, at most
`pixel_limit` pixels); per-view intrinsics follow the resize, and the outputs are resampled (nearest) back
to each view's own size. Predicted poses give the chunk's metric scale only (`pipeline.chunk_scale`).
"""

# ruff: noqa: N812

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap_mapbuilder.drive import Chunk
from priormap_mapbuilder.reconstruction.base import Reconstruction, dataset_poses

PATCH_PX = 14
INSTALL_HINT = "install the official Pi3 code: pip install --no-deps git+https://github.com/yyfz/Pi3"


@dataclass(frozen=True)
class Pi3XConfig:
    """Adapter options.

    Attributes:
        pixel_limit: max H * W of the resized views (Pi3's loader uses 255,000).
        condition_on_poses: pass the dataset poses as a prior.
        condition_on_intrinsics: pass the calibrated intrinsics as a prior.
    """

    pixel_limit: int = 255_000
    condition_on_poses: bool = True
    condition_on_intrinsics: bool = True


def target_size(height_px: int, width_px: int, pixel_limit: int) -> tuple[int, int]:
    """(H, W): multiples of 14, aspect of the input, H * W <= pixel_limit."""
    scale = math.sqrt(pixel_limit / (height_px * width_px))
    h = max(PATCH_PX, math.floor(height_px * scale / PATCH_PX) * PATCH_PX)
    w = max(PATCH_PX, math.floor(width_px * scale / PATCH_PX) * PATCH_PX)
    return h, w


class Pi3XBackend:
    """Runs a Pi3X model (or any module with its contract) on a chunk."""

    name = "pi3x"

    def __init__(self, model: torch.nn.Module, config: Pi3XConfig | None = None, device: str = "cpu") -> None:
        self.model = model.eval().to(device)
        self.config = config or Pi3XConfig()
        self.device = device

    @classmethod
    def from_weights(
        cls, weights: Path | str, config: Pi3XConfig | None = None, device: str = "cpu"
    ) -> Pi3XBackend:
        """Build `pi3.models.pi3x.Pi3X` and load local `model.safetensors` (a file or its directory)."""
        try:
            from pi3.models.pi3x import Pi3X  # type: ignore[import-not-found]  # optional, installed by the user
        except ImportError as exc:
            raise FailedPrecondition("pi3x", f"the `pi3` package is not installed; {INSTALL_HINT}") from exc
        from safetensors.torch import load_file

        path = Path(weights)
        if path.is_dir():
            path = path / "model.safetensors"
        if not path.is_file():
            raise NotFound(
                "pi3x_weights", f"{path} not found (download yyfz233/Pi3X model.safetensors yourself)"
            )
        cfg = config or Pi3XConfig()
        model = Pi3X(use_multimodal=cfg.condition_on_poses or cfg.condition_on_intrinsics)
        state = load_file(str(path))
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing:
            raise InvalidArgument("pi3x_weights", f"{path} lacks {len(missing)} tensors, e.g. {missing[:3]}")
        if unexpected:
            raise InvalidArgument(
                "pi3x_weights", f"{path} has {len(unexpected)} unknown tensors, e.g. {unexpected[:3]}"
            )
        return cls(model, cfg, device)

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        """One forward pass over all views of the chunk."""
        cfg = self.config
        first = chunk.views[0]
        h, w = target_size(*first.size_hw, cfg.pixel_limit)
        images, intrinsics = [], []
        for view in chunk.views:
            vh, vw = view.size_hw
            img = torch.from_numpy(np.array(view.image, dtype=np.float32)).permute(2, 0, 1)[None] / 255.0
            images.append(
                F.interpolate(img, size=(h, w), mode="bilinear", align_corners=False, antialias=True)[0]
            )
            sx, sy = w / vw, h / vh
            k = view.intrinsics
            intrinsics.append(
                torch.tensor(
                    [[k.fx_px * sx, 0.0, k.cx_px * sx], [0.0, k.fy_px * sy, k.cy_px * sy], [0.0, 0.0, 1.0]]
                )
            )
        imgs = torch.stack(images)[None].to(self.device)  # (1, V, 3, H, W)
        kwargs: dict[str, torch.Tensor] = {}
        if cfg.condition_on_intrinsics:
            kwargs["intrinsics"] = torch.stack(intrinsics)[None].to(self.device)  # (1, V, 3, 3)
        if cfg.condition_on_poses:
            poses = dataset_poses(chunk)
            origin = poses[0, :3, 3].copy()
            poses[:, :3, 3] -= origin  # small numbers; Pi3X normalises poses internally anyway
            kwargs["poses"] = torch.from_numpy(poses).float()[None].to(self.device)  # (1, V, 4, 4)
        with torch.no_grad():
            out = self.model(imgs, **kwargs)
        local = out["local_points"][0].float().cpu()  # (V, H, W, 3)
        conf = torch.sigmoid(out["conf"][0, ..., 0].float()).cpu()  # (V, H, W)
        pred = out["camera_poses"][0].double().cpu().numpy()  # (V, 4, 4)
        if local.shape[:3] != (len(chunk.views), h, w):
            raise InvalidArgument(
                "pi3x", f"model returned local_points {tuple(local.shape)}, expected (V, {h}, {w}, 3)"
            )
        points, confs = [], []
        for i, view in enumerate(chunk.views):
            size = view.size_hw
            p = F.interpolate(local[i].permute(2, 0, 1)[None], size=size, mode="nearest")[0].permute(1, 2, 0)
            c = F.interpolate(conf[i][None, None], size=size, mode="nearest")[0, 0]
            points.append(p.numpy().astype(np.float32))
            confs.append(c.numpy().astype(np.float32))
        return Reconstruction(tuple(points), tuple(confs), pred)
