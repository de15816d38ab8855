"""`dinov3` features: dense DINOv3 ViT-S/16 patch features (384-d), multi-scale, upsampled to pixels.

The model is the `transformers` DINOv3 implementation (`DINOv3ViTModel`) loaded from a local directory in
the Hugging Face layout (`config.json` + `model.safetensors`); nothing downloads (`local_files_only`). For
each scale, the image is resized so that its short side is `short_side_px * scale` (sides multiples of 16),
normalised with ImageNet statistics, and the patch tokens (after the class and register tokens) form a
(C, h, w) map; a pixel's feature is the bilinear interpolation of that map at the pixel centre, averaged
over scales (PASTEL-style multi-scale upsampling applied to features).

Notation:
    C: hidden size (384 for ViT-S/16).
    h, w: patch grid of one scale.
    N: sampled pixels.
"""

# ruff: noqa: N812

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF32, NDArrayI64
from priormap_mapbuilder.drive import ViewFrame
from priormap_mapbuilder.features.base import FeatureMap

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Dinov3Config:
    """Resolution of the feature extraction.

    Attributes:
        short_side_px: short image side at scale 1.
        scales: multiplicative scales averaged.
    """

    short_side_px: int = 448
    scales: tuple[float, ...] = (1.0, 1.5)


@dataclass(frozen=True, eq=False)
class _PatchMaps:
    maps: tuple[torch.Tensor, ...]  # each (1, C, h, w)
    height_px: int
    width_px: int

    def sample(self, rows: NDArrayI64, cols: NDArrayI64) -> NDArrayF32:
        if rows.size == 0:
            return np.zeros((0, self.maps[0].shape[1]), np.float32)
        x = (torch.from_numpy(cols.astype(np.float32)) + 0.5) / self.width_px * 2 - 1
        y = (torch.from_numpy(rows.astype(np.float32)) + 0.5) / self.height_px * 2 - 1
        grid = torch.stack([x, y], dim=-1)[None, None]  # (1, 1, N, 2)
        acc = torch.zeros((rows.size, self.maps[0].shape[1]))
        for fmap in self.maps:
            acc += F.grid_sample(fmap, grid, mode="bilinear", align_corners=False)[0, :, 0].T  # (N, C)
        out: NDArrayF32 = (acc / len(self.maps)).numpy().astype(np.float32)
        return out


class Dinov3Features:
    """DINOv3 dense features from a local model."""

    name = "dinov3"

    def __init__(
        self, model: torch.nn.Module, config: Dinov3Config | None = None, device: str = "cpu"
    ) -> None:
        """Wrap a `DINOv3ViTModel` (any size; the tests use a tiny random-weight one)."""
        self.model = model.eval().to(device)
        self.config = config or Dinov3Config()
        self.device = device
        cfg: Any = model.config  # a transformers PreTrainedModel config
        self.dim = int(cfg.hidden_size)
        self.patch_px = int(cfg.patch_size)
        self.prefix_tokens = 1 + int(cfg.num_register_tokens)
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    @classmethod
    def from_pretrained(
        cls, path: Path | str, config: Dinov3Config | None = None, device: str = "cpu"
    ) -> Dinov3Features:
        """Load weights from a local directory; never downloads."""
        from transformers import DINOv3ViTModel

        path = Path(path)
        if not (path / "config.json").is_file():
            raise NotFound(
                "dinov3_weights", f"{path} holds no config.json (a local Hugging Face model directory)"
            )
        try:
            model = DINOv3ViTModel.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as exc:
            raise InvalidArgument("dinov3_weights", f"cannot load {path}: {exc}") from exc
        return cls(model, config, device)

    def extract(self, view: ViewFrame) -> FeatureMap | None:
        """Patch-feature maps of one view at every scale."""
        h, w = view.size_hw
        image = torch.from_numpy(np.array(view.image, dtype=np.float32)).permute(2, 0, 1)[None] / 255.0
        maps = []
        with torch.no_grad():
            for scale in self.config.scales:
                factor = self.config.short_side_px * scale / min(h, w)
                th = max(self.patch_px, round(h * factor / self.patch_px) * self.patch_px)
                tw = max(self.patch_px, round(w * factor / self.patch_px) * self.patch_px)
                x = F.interpolate(image, size=(th, tw), mode="bilinear", align_corners=False, antialias=True)
                x = ((x - self._mean) / self._std).to(self.device)
                tokens = self.model(pixel_values=x).last_hidden_state  # (1, 1 + R + h*w, C)
                patches = tokens[:, self.prefix_tokens :]  # (1, h*w, C)
                gh, gw = th // self.patch_px, tw // self.patch_px
                maps.append(
                    patches.reshape(1, gh, gw, self.dim).permute(0, 3, 1, 2).float().cpu()
                )  # (1, C, h, w)
        return _PatchMaps(tuple(maps), h, w)
