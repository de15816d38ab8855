"""Image-map grid masking for training (DualViewMapDet's GridMask on images and GridMaskPcl on prior points).

Randomness lives here, drawn from a caller's generators before the forward pass, never inside the model.
The image mask and the prior mask draw from separate streams, so that a camera-only run and a run with a
prior, given the same seed, black out the same image squares at every step: rows of an ablation then
differ by the prior alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from priormap.data.dataset import Batch
from priormap_perception.model.config import GridMaskConfig


def grid_mask_batch(
    batch: Batch, config: GridMaskConfig, image_rng: np.random.Generator, prior_rng: np.random.Generator
) -> Batch:
    """With probability `prob` each: black out a grid of image squares, and keep only stripes of prior points.

    Image mask (mode 1, as GridMask): a period d in [H/7, H/3] px, squares of ratio x d set to 0, one random
    offset and rotation-free layout shared by the batch. Point mask (GridMaskPcl mode 1): a period in
    `point_period_m`, keep points whose x or y phase lies in the first `ratio` of the period. Then each
    sample loses its whole prior with probability `prior_drop_prob` (nothing is drawn when it is 0).
    The image mask draws only from `image_rng`, the rest only from `prior_rng` (and only with a prior).
    """
    images = batch.images
    if image_rng.random() < config.prob:
        h, w = images.shape[-2:]
        d = int(image_rng.integers(max(2, h // 7), max(3, h // 3 + 1)))
        side = max(1, int(d * config.ratio))
        oy, ox = int(image_rng.integers(d)), int(image_rng.integers(d))
        rows = ((torch.arange(h) + oy) % d) < side
        cols = ((torch.arange(w) + ox) % d) < side
        keep = ~(rows[:, None] & cols[None, :])  # (H, W)
        images = images * keep.to(images.dtype)
    prior_mask = batch.prior_mask
    if batch.prior_points is not None and prior_mask is not None and prior_rng.random() < config.prob:
        lo, hi = config.point_period_m
        period = float(prior_rng.uniform(lo, hi))
        start = prior_rng.uniform(0, period, size=2)
        xy = batch.prior_points[..., :2]
        phase = torch.remainder(xy - torch.tensor(start, dtype=xy.dtype), period) < config.ratio * period
        prior_mask = prior_mask & (phase[..., 0] | phase[..., 1])
    if batch.prior_points is not None and prior_mask is not None and config.prior_drop_prob > 0:
        dropped = torch.from_numpy(prior_rng.random(prior_mask.shape[0]) < config.prior_drop_prob)  # (B,)
        prior_mask = prior_mask & ~dropped[:, None]
    return dataclasses.replace(batch, images=images, prior_mask=prior_mask)
