"""Deformable aggregation against a naive per-point bilinear reference; projection masks."""

from __future__ import annotations

import math

import torch

from priormap_perception.model.config import BevGridConfig
from priormap_perception.model.deform import (
    Cameras,
    _aggregate_dense,
    aggregate,
    project_to_bev,
    project_to_images,
)

from .fixtures import ring_cameras


def bilinear(fmap: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """(C, h, w) map sampled at normalised (u, v), align_corners=False, zeros outside."""
    c, h, w = fmap.shape
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(c)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wt = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < w and 0 <= yi < h:
                out += wt * fmap[:, yi, xi]
    return out


def test_aggregate_matches_naive_reference() -> None:
    g = torch.Generator().manual_seed(0)
    B, A, N, P, G, E = 2, 3, 2, 4, 2, 6
    features = [torch.randn(B, N, E, 5, 7, generator=g), torch.randn(B, N, E, 3, 4, generator=g)]
    uv = torch.rand(B, A, N, P, 2, generator=g) * 1.2 - 0.1
    valid = (uv > 0).all(-1) & (uv < 1).all(-1)
    weights = torch.rand(B, A, N, len(features), P, G, generator=g)
    out = aggregate(features, uv, valid, weights)
    assert out.shape == (B, A, E)
    ref = torch.zeros(B, A, E)
    for b in range(B):
        for a in range(A):
            for n in range(N):
                for lvl, fmap in enumerate(features):
                    for p in range(P):
                        if not valid[b, a, n, p]:
                            continue
                        s = bilinear(fmap[b, n], float(uv[b, a, n, p, 0]), float(uv[b, a, n, p, 1]))
                        w = weights[b, a, n, lvl, p].repeat_interleave(E // G)
                        ref[b, a] += w * s
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_sampling_only_valid_pairs_equals_sampling_all_and_keeps_gradients() -> None:
    g = torch.Generator().manual_seed(1)
    B, A, N, P, G, E = 2, 5, 3, 6, 2, 8
    features = [torch.randn(B, N, E, 6, 9, generator=g, requires_grad=True) for _ in range(2)]
    uv = torch.rand(B, A, N, P, 2, generator=g) * 1.6 - 0.3
    valid = (uv > 0).all(-1) & (uv < 1).all(-1)
    valid[1] = False  # a sample with no valid pair at all
    weights = torch.rand(B, A, N, len(features), P, G, generator=g, requires_grad=True)
    dense = _aggregate_dense(features, uv, valid, weights)
    sparse = aggregate(features, uv, valid, weights)
    torch.testing.assert_close(sparse, dense, atol=1e-5, rtol=1e-5)
    grads = torch.autograd.grad(sparse.square().sum(), [*features, weights])
    expected = torch.autograd.grad(dense.square().sum(), [*features, weights])
    for got, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert not aggregate(features, uv, torch.zeros_like(valid), weights).any()


def test_projection_masks_points_behind_and_outside() -> None:
    intrinsics, ego_T_cam = ring_cameras(1, 1, (32, 48))  # one camera looking along +x
    cams = Cameras(intrinsics, ego_T_cam, (32, 48))
    points = torch.tensor([[[[10.0, 0.0, 1.5], [-10.0, 0.0, 1.5], [10.0, 30.0, 1.5], [10.0, 1.0, 1.0]]]])
    uv, valid = project_to_images(points, cams)
    assert valid[0, 0, 0].tolist() == [True, False, False, True]
    torch.testing.assert_close(uv[0, 0, 0, 0], torch.tensor([0.5, 0.5]))
    # 1 m left of the axis at 10 m: u = cx - f * 0.1 = 24 - 2.4 px; 0.5 m below: v = 16 + 1.2 px.
    torch.testing.assert_close(uv[0, 0, 0, 3], torch.tensor([21.6 / 48, 17.2 / 32]))
    grid = BevGridConfig()
    uv_bev, valid_bev = project_to_bev(torch.tensor([[[[0.0, 25.6, 0.0], [60.0, 0.0, 0.0]]]]), grid)
    torch.testing.assert_close(uv_bev[0, 0, 0, 0], torch.tensor([0.5, 0.75]))
    assert valid_bev[0, 0, 0].tolist() == [True, False]
