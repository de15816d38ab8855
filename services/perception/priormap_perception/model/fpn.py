"""Feature pyramid network over the backbone's strides 4-32 (lateral 1x1, top-down sum, 3x3 output)."""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap_perception.model.config import FPNConfig


class FPN(nn.Module):
    """Top-down pyramid: every level gets `config.channels` channels."""

    def __init__(self, in_channels: Sequence[int], config: FPNConfig) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, config.channels, 1) for c in in_channels)
        self.output = nn.ModuleList(
            nn.Conv2d(config.channels, config.channels, 3, padding=1) for _ in in_channels
        )

    def forward(self, features: Sequence[Tensor]) -> list[Tensor]:
        """Maps at strides 4..32 (fine to coarse) -> the same strides with `channels` channels."""
        laterals = [conv(x) for conv, x in zip(self.lateral, features, strict=True)]
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:])
        return [conv(x) for conv, x in zip(self.output, laterals, strict=True)]
