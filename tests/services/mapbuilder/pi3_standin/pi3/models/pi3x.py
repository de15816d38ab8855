"""Stand-in `Pi3X`: honours the official input/output contract with a known answer.

Every pixel gets depth `depth_m / scale` along its ray (rays from the given intrinsics, pixel centres), and
the predicted camera poses are the given poses with translations divided by `scale`, so a correct adapter
plus the metric alignment recovers depth `depth_m` exactly. Both values are parameters, so they come from
the weights file like real weights do.
"""

from __future__ import annotations

import torch
from torch import nn


class Pi3X(nn.Module):
    def __init__(self, ckpt: object = None, use_multimodal: bool = True) -> None:
        super().__init__()
        self.use_multimodal = use_multimodal
        self.depth_m = nn.Parameter(torch.tensor(1.0))
        self.scale = nn.Parameter(torch.tensor(1.0))
        self.calls: list[dict[str, object]] = []

    def forward(
        self,
        imgs: torch.Tensor,
        depths: torch.Tensor | None = None,
        intrinsics: torch.Tensor | None = None,
        rays: torch.Tensor | None = None,
        poses: torch.Tensor | None = None,
        with_prior: bool = True,
        **_: object,
    ) -> dict[str, torch.Tensor]:
        b, n, c, h, w = imgs.shape
        assert c == 3 and h % 14 == 0 and w % 14 == 0, imgs.shape
        assert float(imgs.min()) >= 0.0 and float(imgs.max()) <= 1.0
        assert intrinsics is not None and intrinsics.shape == (b, n, 3, 3)
        assert poses is not None and poses.shape == (b, n, 4, 4)
        self.calls.append({"shape": tuple(imgs.shape), "intrinsics": intrinsics.clone()})
        u = torch.arange(w, dtype=torch.float32) + 0.5
        v = torch.arange(h, dtype=torch.float32) + 0.5
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        k = intrinsics[..., None, None, :, :]  # (B, N, 1, 1, 3, 3)
        x = (uu - k[..., 0, 2]) / k[..., 0, 0]
        y = (vv - k[..., 1, 2]) / k[..., 1, 1]
        rays_ = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # (B, N, H, W, 3)
        local = rays_ * (self.depth_m / self.scale)
        camera_poses = poses.clone()
        camera_poses[..., :3, 3] = camera_poses[..., :3, 3] / self.scale
        conf = torch.full((b, n, h, w, 1), 3.0)  # logits: sigmoid(3) = 0.95
        return {
            "local_points": local,
            "conf": conf,
            "camera_poses": camera_poses,
            "points": local,
            "metric": torch.ones(b),
        }
