"""LSS geometry, pooling against a dense frustum sum and depth targets; voxels and spconv against dense."""

from __future__ import annotations

import warnings

import pytest
import torch

from priormap_perception.model import map_encoder
from priormap_perception.model.config import BevGridConfig, LSSConfig, MapEncoderConfig
from priormap_perception.model.lss import LiftSplat, depth_loss, depth_targets
from priormap_perception.model.map_encoder import MapEncoder, Voxelizer, densify, spconv

from .fixtures import ring_cameras


def test_geometry_and_pooling_match_dense_frustum() -> None:
    cfg = LSSConfig(stride=8, depth_range_m=(1.0, 40.0, 3.0), channels=3, mid_channels=8, pool_chunk=97)
    grid = BevGridConfig(size=16)
    lss = LiftSplat(4, cfg, grid, (32, 64))
    intrinsics, ego_T_cam = ring_cameras(2, 3, (32, 64))
    points = lss.geometry(intrinsics, ego_T_cam)  # (B, N, D, h, w, 3)
    assert points.shape == (2, 3, cfg.num_bins, 4, 8, 3)
    # Pixel (u=36, v=20) of camera 0 (f=32, c=(32, 16)) in bin 2, [7, 10) m, placed at its centre 8.5 m:
    # 4 px right and down, 4 * 8.5 / 32 = 1.0625 m.
    p = points[0, 0, 2, 2, 4]
    torch.testing.assert_close(p, torch.tensor([8.5, -1.0625, 1.5 - 1.0625]))
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 3, cfg.num_bins, 4, 8, generator=g)
    context = torch.randn(2, 3, 3, 4, 8, generator=g)
    bev = lss.splat(lss.plan(intrinsics, ego_T_cam), depth, context)
    # Dense reference: materialise the frustum and scatter cell by cell.
    ref = torch.zeros(2, 3, 16, 16)
    cell = 102.4 / 16
    for idx in torch.cartesian_prod(*[torch.arange(s) for s in points.shape[:5]]):
        b, n, d, v, u = idx.tolist()
        x, y, z = points[b, n, d, v, u].tolist()
        col, row = int((x + 51.2) // cell), int((y + 51.2) // cell)
        if 0 <= col < 16 and 0 <= row < 16 and -5.0 <= z < 3.0:
            ref[b, :, row, col] += depth[b, n, d, v, u] * context[b, n, :, v, u]
    torch.testing.assert_close(bev, ref, atol=1e-4, rtol=1e-4)


def test_depth_targets_take_the_nearest_point_per_patch() -> None:
    cfg = LSSConfig(depth_range_m=(1.0, 60.0, 0.5))
    depth = torch.zeros(1, 1, 16, 16)
    depth[0, 0, 1, 1] = 10.0
    depth[0, 0, 5, 6] = 4.2  # same 8x8 patch, nearer
    depth[0, 0, 12, 12] = 80.0  # beyond the bins
    index, valid = depth_targets(depth, 8, cfg)
    assert valid[0, 0].tolist() == [[True, False], [False, False]]
    assert int(index[0, 0, 0, 0]) == 6  # (4.2 - 1) / 0.5 = 6.4
    probs = torch.full((1, 1, cfg.num_bins, 2, 2), 1.0 / cfg.num_bins)
    peaked = probs.clone()
    peaked[0, 0, :, 0, 0] = 1e-4
    peaked[0, 0, 6, 0, 0] = 1.0
    assert float(depth_loss(peaked, depth, cfg)) < float(depth_loss(probs, depth, cfg))
    assert float(depth_loss(probs, torch.zeros_like(depth), cfg)) == 0.0


def test_voxelizer_means_points_per_voxel() -> None:
    cfg = MapEncoderConfig(voxel_m=(0.8, 0.8, 0.8), descriptor_dim=2, stage_channels=(8, 8, 8), channels=4)
    vox = Voxelizer(cfg, BevGridConfig(size=32))
    pts = torch.zeros(1, 4, 9)
    pts[0, 0, :3] = torch.tensor([0.1, 0.1, 0.1])
    pts[0, 1, :3] = torch.tensor([0.3, 0.5, 0.15])  # same voxel
    pts[0, 0, 3], pts[0, 1, 3] = 0.2, 0.6  # confidence
    pts[0, 2, :3] = torch.tensor([-10.0, 5.0, 1.0])
    pts[0, 3, :3] = torch.tensor([100.0, 0.0, 0.0])  # outside
    voxels = vox(pts, torch.ones(1, 4, dtype=torch.bool))
    assert voxels.coords.shape == (2, 4)
    first = (voxels.coords[:, 3] == 64).nonzero()[0, 0]  # x cell of 0.1 m: (0.1 + 51.2) / 0.8 = 64
    assert voxels.coords[first].tolist() == [0, 3, 64, 64]  # z (0.1 + 3) / 0.8 = 3
    torch.testing.assert_close(voxels.features[first, 6], torch.tensor(0.4))  # mean confidence


def _sorted_voxel_means(points: torch.Tensor, mask: torch.Tensor, vox: Voxelizer) -> torch.Tensor:
    """The means the voxeliser replaced: sort the keys (`torch.unique`), `index_add_` the points."""
    points = points[..., : vox.feature_channels].float()
    cell = torch.floor((points[..., :3] - vox.lower_m) / vox.voxel_m).long()
    size = torch.tensor(vox.shape_xyz)
    b, n = torch.nonzero(mask & ((cell >= 0) & (cell < size)).all(dim=-1), as_tuple=True)
    cell = cell[b, n]
    key = ((b * size[2] + cell[:, 2]) * size[1] + cell[:, 1]) * size[0] + cell[:, 0]
    unique, inverse = torch.unique(key, return_inverse=True)
    count = torch.zeros(unique.numel()).index_add_(0, inverse, torch.ones(key.numel()))
    return torch.zeros(unique.numel(), points.shape[-1]).index_add_(0, inverse, points[b, n]) / count[:, None]


@pytest.mark.parametrize("dense_keys", [True, False])
def test_voxelizer_equals_sorting_and_index_add_bit_for_bit(
    dense_keys: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not dense_keys:  # the fallback for key spaces too large for the occupancy grid
        monkeypatch.setattr(map_encoder, "DENSE_KEYS_MAX", 0)
    cfg = MapEncoderConfig(voxel_m=(0.8, 0.8, 0.8), descriptor_dim=2, stage_channels=(8, 8, 8), channels=4)
    vox = Voxelizer(cfg, BevGridConfig(size=32))
    g = torch.Generator().manual_seed(3)
    points = torch.rand(2, 20_000, 9, generator=g)
    points[..., :2] = points[..., :2] * 120.0 - 60.0  # some beyond the +-51.2 m grid
    points[..., 2] = points[..., 2] * 10.0 - 4.0  # some beyond the z range
    mask = torch.rand(2, 20_000, generator=g) > 0.2
    voxels = vox(points, mask)
    means = _sorted_voxel_means(points, mask, vox)
    assert voxels.features.shape[0] == means.shape[0] > 1000
    assert torch.equal(voxels.features[:, 6:], means[:, 3:])  # the per-point features, bit for bit
    assert int(voxels.coords[:, 0].max()) == 1  # both samples


def _dense_conv_check(conv: torch.nn.Module, subm: bool) -> None:
    g = torch.Generator().manual_seed(0)
    shape = (6, 7, 8)
    coords = torch.unique(
        torch.stack(
            [torch.zeros(30, dtype=torch.long), *(torch.randint(0, s, (30,), generator=g) for s in shape)], 1
        ),
        dim=0,
    )
    feats = torch.randn(coords.shape[0], 3, generator=g, requires_grad=True)
    x = spconv.SparseConvTensor(feats, coords.int(), list(shape), 1)
    out = conv(x)
    dense_out = densify(out)  # (1, C, Z, Y, X)
    dense_in = torch.zeros(1, 3, *shape)
    feats_ref = feats.detach().clone().requires_grad_(True)
    dense_in[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats_ref
    weight = (
        conv.weight.detach().clone().permute(0, 4, 1, 2, 3).requires_grad_(True)
    )  # KRSC -> (O, I, k, k, k)
    ref = torch.nn.functional.conv3d(dense_in, weight, padding=1, stride=conv.stride)
    if subm:  # a submanifold conv keeps only the input sites
        site = torch.zeros(1, 1, *shape)
        site[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = 1.0
        ref = ref * site
    torch.testing.assert_close(dense_out, ref, atol=1e-4, rtol=1e-4)
    upstream = torch.randn(ref.shape, generator=g)
    (dense_out * upstream).sum().backward()
    (ref * upstream).sum().backward()
    torch.testing.assert_close(feats.grad, feats_ref.grad, atol=1e-4, rtol=1e-4)
    assert conv.weight.grad is not None and weight.grad is not None
    torch.testing.assert_close(conv.weight.grad.permute(0, 4, 1, 2, 3), weight.grad, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("subm", [True, False])
def test_spconv_forward_and_backward_match_dense_conv(subm: bool) -> None:
    torch.manual_seed(0)
    conv = (
        spconv.SubMConv3d(3, 4, 3, padding=1, bias=False)
        if subm
        else spconv.SparseConv3d(3, 4, 3, stride=2, padding=1, bias=False)
    )
    _dense_conv_check(conv, subm)


def test_densify_matches_spconv_dense_without_its_warning() -> None:
    g = torch.Generator().manual_seed(3)
    shape = (3, 5, 6)
    flat = torch.randperm(2 * 3 * 5 * 6, generator=g)[:40]  # distinct (batch, z, y, x) sites
    coords = torch.stack([flat // 90, flat // 30 % 3, flat // 6 % 5, flat % 6], dim=1).int()
    feats = torch.randn(40, 4, generator=g, requires_grad=True)
    x = spconv.SparseConvTensor(feats, coords, list(shape), 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # spconv's own `dense()` warns here
        ours = densify(x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = x.dense()
    assert ours.shape == (2, 4, *shape)
    torch.testing.assert_close(ours, theirs, atol=0.0, rtol=0.0)
    assert int((ours != 0).any(dim=1).sum()) == 40  # only the occupied sites are non-zero
    upstream = torch.randn(ours.shape, generator=g)
    (ours * upstream).sum().backward()
    b, z, y, xx = coords.long().unbind(1)
    assert feats.grad is not None
    torch.testing.assert_close(feats.grad, upstream.permute(0, 2, 3, 4, 1)[b, z, y, xx])


def test_map_encoder_grid_and_empty_patch() -> None:
    cfg = MapEncoderConfig(voxel_m=(0.8, 0.8, 0.8), descriptor_dim=2, stage_channels=(8, 8, 8), channels=4)
    enc = MapEncoder(cfg, BevGridConfig(size=32))
    pts = torch.rand(2, 50, 9) * 20
    mask = torch.ones(2, 50, dtype=torch.bool)
    out = enc(pts, mask, 2)
    assert out.shape == (2, 4, 32, 32) and out.abs().sum() > 0
    # Cells without any point in their receptive field stay exactly zero (no bias anywhere).
    assert not out[:, :, :8, :8].any()
    assert not enc(pts, torch.zeros_like(mask), 2).any()
    assert not enc(None, None, 2).any()
    no_points = enc(torch.zeros(2, 0, 9), torch.zeros(2, 0, dtype=torch.bool), 2)  # a patch of 0 points
    assert no_points.shape == (2, 4, 32, 32) and not no_points.any()


def test_map_encoder_is_exact_with_several_threads() -> None:
    """spconv's CPU kernels race with several threads; the encoder must give the one-thread result anyway.

    With a few hundred voxels and two threads, unguarded calls differ from each other by 0.3 % to several
    per cent in the output and the gradients (`spconv_compat`).
    """
    from priormap_perception.model.presets import preset

    from .fixtures import make_batch

    torch.manual_seed(0)
    cfg = preset("tiny")
    assert cfg.map_encoder is not None
    enc = MapEncoder(cfg.map_encoder, cfg.grid)
    batch = make_batch(cfg)
    assert batch.prior_points is not None and batch.prior_mask is not None
    weights = torch.linspace(0, 1, 2 * cfg.map_encoder.channels * cfg.grid.size**2).view(2, -1, 32, 32)

    def run() -> tuple[torch.Tensor, torch.Tensor]:
        enc.zero_grad()
        out = enc(batch.prior_points, batch.prior_mask, 2)
        (out * weights).sum().backward()
        grads = torch.cat([p.grad.flatten() for p in enc.parameters() if p.grad is not None])
        return out.detach(), grads

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        reference = run()
        torch.set_num_threads(2)
        for _ in range(3):
            out, grads = run()
            # torch's own threaded reductions may reorder float sums (about 1e-6 of the norm); the race
            # costs 1e-3 and more
            assert float((out - reference[0]).norm() / reference[0].norm()) < 1e-5
            assert float((grads - reference[1]).norm() / reference[1].norm()) < 1e-4
    finally:
        torch.set_num_threads(threads)
    assert torch.get_num_threads() == threads
