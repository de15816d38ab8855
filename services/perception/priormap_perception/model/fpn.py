"""Feature pyramid network over the backbone's strides 4-32 (lateral 1x1, top-down sum, 3x3 output).

Notation:
    B: frames; N: cameras; E: channels; h, w: size of one level.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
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


def unit_scale(levels: Sequence[Tensor]) -> list[Tensor]:
    """Divide each frame's pyramid by its root-mean-square, one scalar per frame for all levels.

    Nothing bounds the pyramid's scale: the top-down sums add up, and training lets it drift far above the
    unit scale of the layer-normed instance features that the sampled image features join in the decoder.
    One scalar per frame keeps the levels' relative scale and every contrast inside a frame, and a frame's
    result does not depend on the other frames of its batch (a norm per pixel or per image would also
    blow up the near-constant features of empty views). The scale is not differentiated: it normalises,
    and the loss cannot push it. `docs/experiments/` has what it changed in the fit check.

    Args:
        levels: L maps, each (B, N, E, h, w).

    Returns:
        The same maps, divided by the frame's RMS over all of them.
    """
    with torch.no_grad():
        mean_square = torch.stack([f.float().pow(2).flatten(1).mean(dim=1) for f in levels])  # (L, B)
        rms = mean_square.mean(dim=0).sqrt().clamp(min=1e-6)  # (B,)
    return [f / rms.to(f.dtype).view(-1, 1, 1, 1, 1) for f in levels]
