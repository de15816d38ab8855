"""Auxiliary perspective supervision: class heatmaps of the projected box centres in every camera.

A randomly initialised image path learns where objects are only through the sparse heads, whose few
matched queries give it a weak signal. This head adds a dense one during training: for every camera and
class, a heatmap that peaks at the projected centre of each labelled box, with a Gaussian spread sized
by the box's projected extent (CenterNet-style targets, the Gaussian focal loss). At inference nothing
reads it.

Notation:
    B: batch size; N: cameras; M: boxes of one sample; K: classes; h, w: the heatmap's size (one FPN
    level).
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.anchors import COS_YAW, SIN_YAW, H, W, X, Z
from priormap_perception.model.config import PerspectiveConfig
from priormap_perception.model.deform import Cameras

PRIOR_PROB = 0.01


def heatmap_convs(channels: int, num_classes: int) -> nn.Sequential:
    """3x3 conv, ReLU, 1x1 conv to class logits, whose bias starts every class at `PRIOR_PROB`."""
    layers = nn.Sequential(
        nn.Conv2d(channels, channels, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(channels, num_classes, 1),
    )
    last = layers[-1]
    assert isinstance(last, nn.Conv2d) and last.bias is not None
    nn.init.constant_(last.bias, -math.log((1 - PRIOR_PROB) / PRIOR_PROB))
    return layers


class PerspectiveHead(nn.Module):
    """`heatmap_convs` on one FPN level (shared across cameras)."""

    def __init__(self, channels: int, num_classes: int) -> None:
        super().__init__()
        self.layers = heatmap_convs(channels, num_classes)

    def forward(self, level: Tensor) -> Tensor:
        """(B, N, E, h, w) -> (B, N, K, h, w) logits."""
        B, N = level.shape[:2]
        out: Tensor = self.layers(level.flatten(0, 1))
        return out.view(B, N, *out.shape[1:])


def box_corners(centre: Tensor, size_lwh: Tensor, yaw: Tensor) -> Tensor:
    """(M, 3) centres, (M, 3) length-width-height, (M,) headings -> (M, 8, 3) corners in the same frame."""
    signs = torch.tensor(
        [[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)],
        dtype=centre.dtype,
        device=centre.device,
    )  # (8, 3), box units
    local = signs[None] * size_lwh[:, None]  # (M, 8, 3)
    c, s = yaw.cos()[:, None], yaw.sin()[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return torch.stack([x, y, local[..., 2]], dim=-1) + centre[:, None]


def heatmap_targets(
    boxes: Sequence[Tensor],
    labels: Sequence[Tensor],
    intrinsics: Tensor,
    ego_T_cam: Tensor,
    image_hw: tuple[int, int],
    num_classes: int,
    config: PerspectiveConfig,
) -> Tensor:
    """Per-camera class heatmaps of the boxes' projected centres.

    A box whose centre lies in front of a camera (depth >= `min_depth_m`) and inside its image puts a
    peak of exactly 1 in the cell holding the projected centre; around it an axis-aligned Gaussian with
    sigmas of one sixth of the projected corners' extent (at least `min_sigma_cells`) decays, so the peak
    region covers the object. Overlapping boxes of one class take the maximum.

    Args:
        boxes: B tensors (M_i, >=8) encoded boxes in the (augmented) ego frame.
        labels: B tensors (M_i,) class indices.
        intrinsics: (B, N, 3, 3) of the network-input images.
        ego_T_cam: (B, N, 4, 4) camera-to-(augmented) ego.
        image_hw: network-input size (H, W).
        num_classes: K.
        config: stride, minimum sigma and depth.

    Returns:
        (B, N, K, h, w) targets in [0, 1], h = H / stride, w = W / stride.
    """
    Hi, Wi = image_hw
    s = config.stride
    h, w = Hi // s, Wi // s
    B, N = intrinsics.shape[:2]
    img_T_ego = Cameras(intrinsics, ego_T_cam, image_hw).img_T_ego()  # (B, N, 3, 4)
    gy = torch.arange(h, dtype=torch.float32, device=intrinsics.device) + 0.5  # cell centres, cell units
    gx = torch.arange(w, dtype=torch.float32, device=intrinsics.device) + 0.5
    out = torch.zeros(B, N, num_classes, h * w, device=intrinsics.device)
    for b in range(B):
        m = boxes[b].shape[0]
        if m == 0:
            continue
        box = boxes[b].float()
        centre_m = box[:, X : Z + 1]
        yaw = torch.atan2(box[:, SIN_YAW], box[:, COS_YAW])
        corners = box_corners(centre_m, box[:, W : H + 1].exp()[:, [1, 0, 2]], yaw)  # wlh -> lwh
        points = torch.cat([centre_m[:, None], corners], dim=1)  # (M, 9, 3): centre, corners
        homo = F.pad(points, (0, 1), value=1.0)
        pix = torch.einsum("nij,mpj->nmpi", img_T_ego[b], homo)  # (N, M, 9, 3)
        depth = pix[..., 2]
        uv = pix[..., :2] / depth.clamp(min=1e-3)[..., None] / s  # (N, M, 9, 2) cell units
        centre, centre_depth = uv[:, :, 0], depth[:, :, 0]  # (N, M, 2), (N, M)
        inside = (centre[..., 0] >= 0) & (centre[..., 0] < w) & (centre[..., 1] >= 0) & (centre[..., 1] < h)
        valid = inside & (centre_depth >= config.min_depth_m)  # (N, M)
        # Extent from the corners in front of the camera, bounded by the image.
        front = depth[:, :, 1:] > 1e-3  # (N, M, 8)
        big = torch.tensor(float("inf"), device=uv.device)
        corners = uv[:, :, 1:]
        lo = torch.where(front[..., None], corners, big).amin(dim=2)  # (N, M, 2)
        hi = torch.where(front[..., None], corners, -big).amax(dim=2)
        bound = torch.tensor([float(w), float(h)], device=uv.device)
        extent = (hi.clamp(min=0.0).minimum(bound) - lo.clamp(min=0.0).minimum(bound)).clamp(min=0.0)
        sigma = (extent / 6.0).clamp(min=config.min_sigma_cells)  # (N, M, 2)
        dx = (gx[None, None] - centre[..., 0:1]) / sigma[..., 0:1]  # (N, M, w)
        dy = (gy[None, None] - centre[..., 1:2]) / sigma[..., 1:2]  # (N, M, h)
        gauss = torch.exp(-0.5 * (dy[..., :, None] ** 2 + dx[..., None, :] ** 2)).flatten(2)  # (N, M, h w)
        peak = centre[..., 1].floor().clamp(0, h - 1) * w + centre[..., 0].floor().clamp(0, w - 1)
        gauss = gauss.scatter(2, peak.long()[..., None], 1.0)
        gauss = gauss * valid[..., None]
        index = labels[b].to(intrinsics.device).long()[None, :, None].expand(N, m, h * w)
        out[b] = out[b].scatter_reduce(1, index, gauss, reduce="amax")
    return out.view(B, N, num_classes, h, w)
