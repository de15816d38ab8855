"""Prior-patch encoder: voxelise the points, run a SECOND-style sparse 3D net (spconv), densify to the BEV.

Notation:
    B: batch size; N: prior points per sample (padded); F: point features after xyz;
    V: occupied voxels in the batch; Z, Y, X: voxel grid (z, rows = y, columns = x); S: BEV cells per side.

Per-point features (`priormap_perception.prior.PriorLayout`): xyz (3), confidence (1), RGB in [0, 1] (3),
optionally log(1 + traversal count) (1), descriptor (D). A voxel's input is the mean of its points plus
the offset of that mean from the voxel centre. Voxels exist only where points are, and no layer adds a bias
before the BEV, so an empty patch gives an exactly zero map BEV and the same model runs without a prior.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from typing import Any, cast

import torch
from torch import Tensor, nn

from priormap_perception.model.config import BevGridConfig, MapEncoderConfig
from priormap_perception.model.spconv_compat import import_spconv, single_threaded

SPCONV_DTYPES = (torch.float32, torch.float16)  # feature dtypes spconv 2.3 has kernels for

spconv: Any = import_spconv()  # spconv ships no type information


@dataclass(frozen=True, eq=False)
class Voxels:
    """Occupied voxels of a batch.

    Attributes:
        features: (V, 3 + 3 + F) mean point features and mean offset from the voxel centre.
        coords: (V, 4) int32 (batch, z, y, x).
        batch_size: B.
    """

    features: Tensor
    coords: Tensor
    batch_size: int


class Voxelizer(nn.Module):
    """Average-pools points into voxels of `voxel_m` over the BEV grid's x/y range and `z_range_m`."""

    def __init__(self, config: MapEncoderConfig, grid: BevGridConfig) -> None:
        super().__init__()
        vx, vy, vz = config.voxel_m
        lower = (grid.x_range_m[0], grid.y_range_m[0], config.z_range_m[0])
        upper = (grid.x_range_m[1], grid.y_range_m[1], config.z_range_m[1])
        self.shape_xyz = tuple(
            round((u - lo) / v) for lo, u, v in zip(lower, upper, (vx, vy, vz), strict=True)
        )
        self.register_buffer("lower_m", torch.tensor(lower), persistent=False)
        self.register_buffer("voxel_m", torch.tensor((vx, vy, vz)), persistent=False)
        self.register_buffer("extent_m", torch.tensor(upper) - torch.tensor(lower), persistent=False)
        self.feature_channels = 3 + config.point_channels

    lower_m: Tensor
    voxel_m: Tensor
    extent_m: Tensor

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        """(Z, Y, X)."""
        x, y, z = self.shape_xyz
        return (z, y, x)

    @torch.no_grad()
    def forward(self, points: Tensor, mask: Tensor) -> Voxels:
        """(B, N, 3 + F) points with a (B, N) mask (F >= the configured feature width) -> voxels.

        Linear in the points: voxel keys are deduplicated on a dense occupancy grid (`unique_keys`)
        instead of sorted; the result is the same, bit for bit, as with `torch.unique`.
        """
        B, N = points.shape[:2]
        flat = points[..., : self.feature_channels].float().flatten(0, 1)  # (B N, 3 + F), also for N = 0
        size = torch.tensor(self.shape_xyz, device=points.device)
        cell = torch.floor((flat[:, :3] - self.lower_m) / self.voxel_m)  # (B N, 3) x, y, z
        inside = mask.reshape(-1) & ((cell >= 0) & (cell < size)).all(dim=-1)
        rows = torch.nonzero(inside)[:, 0]  # (K,) in (batch, point) order
        cell = cell[rows].long()
        b = rows // N
        key = ((b * size[2] + cell[:, 2]) * size[1] + cell[:, 1]) * size[0] + cell[:, 0]  # (K,)
        unique, inverse = unique_keys(key, B * int(size.prod()))  # (V,), (K,)
        count = torch.bincount(inverse, minlength=unique.numel()).float()
        feats = flat[rows]  # (K, 3 + F)
        sums = feats.new_zeros(unique.numel(), feats.shape[1]).index_add_(0, inverse, feats)
        mean = sums / count[:, None]  # (V, 3 + F)
        x = unique % size[0]
        y = (unique // size[0]) % size[1]
        z = (unique // (size[0] * size[1])) % size[2]
        vb = unique // (size[0] * size[1] * size[2])
        centre = self.lower_m + (torch.stack([x, y, z], dim=-1).float() + 0.5) * self.voxel_m  # (V, 3)
        offset = (mean[:, :3] - centre) / self.voxel_m
        xyz = (mean[:, :3] - self.lower_m) / self.extent_m * 2.0 - 1.0  # (V, 3) in [-1, 1]
        features = torch.cat([xyz, offset, mean[:, 3:]], dim=-1)  # (V, 6 + F)
        coords = torch.stack([vb, z, y, x], dim=-1).int()  # (V, 4)
        return Voxels(features, coords, B)


DENSE_KEYS_MAX = 1 << 26
"""Key spaces up to this size are deduplicated on a dense occupancy grid (8 MB of flags per 2^26 keys);
larger ones (an unusually fine grid) sort."""


def unique_keys(key: Tensor, num_keys: int) -> tuple[Tensor, Tensor]:
    """`torch.unique(key, return_inverse=True)` for keys in [0, num_keys), in time linear in both."""
    if num_keys > DENSE_KEYS_MAX:
        unique, inverse = torch.unique(key, return_inverse=True)
        return unique, inverse
    occupied = torch.zeros(num_keys, dtype=torch.bool, device=key.device)
    occupied[key] = True
    unique = torch.nonzero(occupied)[:, 0]  # ascending, as torch.unique
    rank = torch.empty(num_keys, dtype=torch.long, device=key.device)
    rank[unique] = torch.arange(unique.numel(), device=key.device)
    return unique, rank[key]


def _bn_relu(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01), nn.ReLU())


class SparseBasicBlock(nn.Module):
    """Two submanifold 3x3x3 convs with a residual (SECOND / CenterPoint `SparseBasicBlock`)."""

    def __init__(self, channels: int, key: str) -> None:
        super().__init__()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=key)
        self.norm1 = _bn_relu(channels)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=key)
        self.norm2 = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)

    def forward(self, x: Any) -> Any:
        """SparseConvTensor -> SparseConvTensor on the same sites."""
        y = self.conv1(x)
        y = y.replace_feature(self.norm1(y.features))
        y = self.conv2(y)
        return y.replace_feature(torch.relu(self.norm2(y.features) + x.features))


def densify(x: Any) -> Tensor:
    """A `spconv.SparseConvTensor` as a dense (B, C, Z, Y, X) tensor, zero where no voxel is.

    spconv's own `dense()` indexes with a list of index tensors, which torch has deprecated (it warns at
    every call, and the meaning is to change to a tensor index); this indexes with a tuple.
    """
    features: Tensor = x.features  # (V, C)
    b, z, y, xx = x.indices.long().unbind(1)  # (V,) each
    out = features.new_zeros(x.batch_size, *x.spatial_shape, features.shape[1])  # (B, Z, Y, X, C)
    out = out.index_put((b, z, y, xx), features)
    return out.permute(0, 4, 1, 2, 3).contiguous()


class SparseEncoder(nn.Module):
    """SECOND-style sparse encoder: input SubM conv, stages (stride-2 sparse conv + basic blocks), densify."""

    def __init__(
        self, config: MapEncoderConfig, spatial_shape: tuple[int, int, int], in_channels: int
    ) -> None:
        super().__init__()
        self.spatial_shape = spatial_shape
        c0 = config.stage_channels[0]
        self.conv_input = spconv.SubMConv3d(in_channels, c0, 3, padding=1, bias=False, indice_key="subm0")
        self.norm_input = _bn_relu(c0)
        self.downs = nn.ModuleList()
        self.down_norms = nn.ModuleList()
        self.stages = nn.ModuleList()
        z = spatial_shape[0]
        width = c0
        for i, channels in enumerate(config.stage_channels):
            if i > 0:
                # x and y: a 2x2 kernel at stride 2 partitions the voxels, so BEV cell o holds exactly
                # the voxels 2o and 2o + 1 and its centre is where LSS and the heads' sampler put it
                # (a 3-wide kernel centres cell o on voxel 2o, half a cell off per stage). z is folded
                # into channels, so its kernel may overlap.
                self.downs.append(
                    spconv.SparseConv3d(
                        width,
                        channels,
                        (3, 2, 2),
                        stride=2,
                        padding=(1, 0, 0),
                        bias=False,
                        indice_key=f"down{i}",
                    )
                )
                self.down_norms.append(_bn_relu(channels))
                z = (z - 1) // 2 + 1
            self.stages.append(
                nn.ModuleList(SparseBasicBlock(channels, f"subm{i}") for _ in range(config.blocks_per_stage))
            )
            width = channels
        self.out_z = z
        self.out_channels = width * z

    def forward(self, voxels: Voxels) -> Tensor:
        """Voxels -> dense (B, C * Z', Y', X')."""
        x = spconv.SparseConvTensor(
            voxels.features, voxels.coords, list(self.spatial_shape), voxels.batch_size
        )
        x = self.conv_input(x)
        x = x.replace_feature(self.norm_input(x.features))
        for i, blocks in enumerate(self.stages):
            if i > 0:
                x = self.downs[i - 1](x)
                x = x.replace_feature(self.down_norms[i - 1](x.features))
            for block in cast(nn.ModuleList, blocks):
                x = block(x)
        dense = densify(x)  # (B, C, Z', Y', X')
        B, C, Z, Y, X = dense.shape
        return dense.reshape(B, C * Z, Y, X)  # (B, C Z', Y', X')


class MapEncoder(nn.Module):
    """Prior points -> map BEV (B, C, S, S), zero where the patch has no points."""

    def __init__(self, config: MapEncoderConfig, grid: BevGridConfig) -> None:
        super().__init__()
        self.config = config
        self.grid_size = grid.size
        self.voxelizer = Voxelizer(config, grid)
        self.encoder = SparseEncoder(
            config, self.voxelizer.spatial_shape, self.voxelizer.feature_channels + 3
        )
        # No bias: an empty cell stays exactly zero.
        self.to_bev = nn.Conv2d(self.encoder.out_channels, config.channels, 1, bias=False)

    def forward(self, points: Tensor | None, mask: Tensor | None, batch_size: int) -> Tensor:
        """(B, N, 3 + F) prior points and (B, N) mask (None: no prior) -> (B, C, S, S)."""
        weight = self.to_bev.weight
        voxels = None if points is None or mask is None else self.voxelizer(points, mask)
        if voxels is None or voxels.features.shape[0] == 0:
            zeros = weight.new_zeros(batch_size, self.config.channels, self.grid_size, self.grid_size)
            # Touch every parameter (with weight 0) so DDP sees the same autograd graph with and without
            # points.
            return zeros + 0.0 * sum(p.sum() for p in self.parameters())
        dense = self._encode(voxels)  # (B, C Z', S, S)
        return torch.relu(self.to_bev(dense.to(weight.dtype)))

    def _encode(self, voxels: Voxels) -> Tensor:
        """The sparse encoder, in float32 where autocast would hand spconv a dtype it has no kernels for.

        spconv 2.3 supports float32 and float16 only: under a bfloat16 autocast its convolutions would
        produce bfloat16 and fail, so they run in float32 with autocast off (float16 runs as is).
        """
        device = voxels.features.device.type
        # spconv's CPU kernels race with more than one thread (`spconv_compat`).
        threads = single_threaded() if device == "cpu" else contextlib.nullcontext()
        with threads:
            if not torch.is_autocast_enabled(device) or torch.get_autocast_dtype(device) in SPCONV_DTYPES:
                dense: Tensor = self.encoder(voxels)
                return dense
            with torch.autocast(device, enabled=False):
                dense = self.encoder(replace(voxels, features=voxels.features.float()))
            return dense
