"""Camera-map BEV fusion: channel concat, 3x3 Conv-BN-ReLU, light ResNet stages and an FPN to full size."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.backbones import BasicBlock
from priormap_perception.model.config import FusionConfig


def conv_bn_relu(cin: int, cout: int, kernel: int = 3) -> nn.Sequential:
    """Conv (no bias) + BN + ReLU, 'same' padding."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BevFuser(nn.Module):
    """(camera BEV, map BEV or None) -> fused BEV (B, out_channels, S, S)."""

    def __init__(self, camera_channels: int, map_channels: int, config: FusionConfig) -> None:
        super().__init__()
        self.stages = nn.ModuleList()
        width = config.channels
        for i, channels in enumerate(config.stage_channels):
            blocks = [
                BasicBlock(width if j == 0 else channels, channels, 2 if (i > 0 and j == 0) else 1)
                for j in range(config.blocks_per_stage)
            ]
            self.stages.append(nn.Sequential(*blocks))
            width = channels
        # FPN back to full resolution: each coarser stage is upsampled and concatenated with the next
        # finer one.
        self.up = nn.ModuleList()
        width = config.stage_channels[-1]
        for channels in reversed(config.stage_channels[:-1]):
            self.up.append(conv_bn_relu(width + channels, channels))
            width = channels
        self.out = nn.Conv2d(width, config.out_channels, 1)
        # Built last, since its width depends on the map channels: every other layer draws the same
        # initial weights with and without a prior. Its camera weights are drawn as the camera-only
        # fuser draws them and its map weights start at zero, so a model with a prior starts as the same
        # function as its camera-only twin of the seed. The map weights get gradients from the first step.
        self.fuse = conv_bn_relu(camera_channels, config.channels)
        if map_channels:
            camera_conv = self.fuse[0]
            assert isinstance(camera_conv, nn.Conv2d)
            conv = nn.Conv2d(camera_channels + map_channels, config.channels, 3, padding=1, bias=False)
            with torch.no_grad():
                conv.weight.zero_()
                conv.weight[:, :camera_channels] = camera_conv.weight
            self.fuse[0] = conv

    def forward(self, camera_bev: Tensor, map_bev: Tensor | None) -> Tensor:
        """(B, Cc, S, S) and (B, Cm, S, S) -> (B, out, S, S)."""
        x = camera_bev if map_bev is None else torch.cat([camera_bev, map_bev.to(camera_bev.dtype)], dim=1)
        x = self.fuse(x)  # (B, channels, S, S)
        skips = []
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        for up, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = up(
                torch.cat(
                    [F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip],
                    dim=1,
                )
            )
        out: Tensor = self.out(x)
        return out
