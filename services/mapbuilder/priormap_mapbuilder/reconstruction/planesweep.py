"""`planesweep` backend: weight-free multi-view plane-sweep stereo in PyTorch over a drive's own posed frames.

For every reference view, fronto-parallel planes at depths uniform in inverse depth are swept; each
source view (temporal neighbours of the same camera and overlapping cameras at the same time) is warped
onto each plane, and the photometric cost is 1 - ZNCC over a small window. Per plane, the costs of the
best half of the valid sources are averaged (robust to occlusion), the winner plane is refined with a
parabola in inverse depth, and the confidence comes from the matching cost: the ZNCC at the winner times
a uniqueness term (how much the winner beats the best plane away from it).

Notation:
    D: depth planes.
    S: source views of one reference view.
    H, W: reference image size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the PyTorch convention)

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32, NDArrayU8
from priormap_mapbuilder.drive import Chunk, ViewFrame
from priormap_mapbuilder.reconstruction.base import Reconstruction, dataset_poses, pixel_rays


@dataclass(frozen=True)
class PlaneSweepConfig:
    """Parameters of the sweep.

    Attributes:
        min_depth_m: nearest plane.
        max_depth_m: farthest plane.
        num_planes: D, uniform in inverse depth.
        temporal_offsets: timestamp offsets of same-camera source views.
        cross_camera: also match the overlapping cameras at the same timestamp.
        max_axis_angle_deg: two cameras overlap when their optical axes differ by less than this.
        window_px: ZNCC window side (odd).
        min_texture: reference windows with an intensity std below this (0..1 scale) get confidence 0.
        ncc_center: ZNCC at which the photometric confidence is 0.5.
        ncc_width: softness of that sigmoid.
        uniqueness_margin: cost margin (winner vs. best plane away from it) giving full uniqueness.
        exclusion_planes: planes around the winner skipped when looking for the runner-up.
        device: torch device.
    """

    min_depth_m: float = 1.0
    max_depth_m: float = 80.0
    num_planes: int = 128
    temporal_offsets: tuple[int, ...] = (-2, -1, 1, 2)
    cross_camera: bool = True
    max_axis_angle_deg: float = 65.0
    window_px: int = 5
    min_texture: float = 0.01
    ncc_center: float = 0.5
    ncc_width: float = 0.1
    uniqueness_margin: float = 0.15
    exclusion_planes: int = 3
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise InvalidArgument("planesweep.min_depth_m", "need 0 < min_depth_m < max_depth_m")
        if self.num_planes < 3 or self.window_px < 1 or self.window_px % 2 == 0:
            raise InvalidArgument("planesweep.num_planes", "need >= 3 planes and an odd window")


def _gray(image: NDArrayU8) -> torch.Tensor:
    rgb = torch.from_numpy(np.array(image, dtype=np.float32)) / 255.0  # (H, W, 3)
    gray = rgb @ torch.tensor([0.299, 0.587, 0.114])
    return gray[None, None]  # (1, 1, H, W)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Separable k x k mean filter with replicated borders (same size out)."""
    r = k // 2
    x = F.pad(x, (r, r, r, r), mode="replicate")
    return F.avg_pool2d(F.avg_pool2d(x, (k, 1), stride=1), (1, k), stride=1)


class PlaneSweepBackend:
    """Plane-sweep stereo on the chunk's own posed views; metric by construction (dataset poses)."""

    name = "planesweep"

    def __init__(self, config: PlaneSweepConfig | None = None) -> None:
        self.config = config or PlaneSweepConfig()
        cfg = self.config
        inv = torch.linspace(
            1.0 / cfg.min_depth_m, 1.0 / cfg.max_depth_m, cfg.num_planes, dtype=torch.float64
        )
        self._inv_depth = inv  # (D,), near to far

    def sources(self, chunk: Chunk, t: int, c: int) -> list[ViewFrame]:
        """Source views of reference (t, c): same camera at the temporal offsets, overlapping cameras at t."""
        out = [
            chunk.view(t + dt, c)
            for dt in self.config.temporal_offsets
            if 0 <= t + dt < len(chunk.timestamps_ns)
        ]
        if self.config.cross_camera:
            ref = chunk.view(t, c)
            axis = ref.city_T_cam.rotation[:, 2]
            cos_max = math.cos(math.radians(self.config.max_axis_angle_deg))
            for c2 in range(len(chunk.cameras)):
                other = chunk.view(t, c2)
                if c2 != c and float(axis @ other.city_T_cam.rotation[:, 2]) > cos_max:
                    out.append(other)
        return out

    def reconstruct(self, chunk: Chunk) -> Reconstruction:
        """Depth and confidence of every view from its sources."""
        points, confs = [], []
        with torch.no_grad():
            for t in range(len(chunk.timestamps_ns)):
                for c in range(len(chunk.cameras)):
                    ref = chunk.view(t, c)
                    depth, conf = self.depth(ref, self.sources(chunk, t, c))
                    points.append(pixel_rays(ref.intrinsics) * depth[..., None])
                    confs.append(conf)
        return Reconstruction(tuple(points), tuple(confs), dataset_poses(chunk))

    def depth(self, ref: ViewFrame, sources: list[ViewFrame]) -> tuple[NDArrayF32, NDArrayF32]:
        """(H, W) depth in metres and (H, W) confidence of `ref` from `sources`."""
        cfg = self.config
        h, w = ref.size_hw
        if not sources:
            return np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
        k = cfg.window_px
        ref_gray = _gray(ref.image)  # (1, 1, H, W)
        mu_r = _box(ref_gray, k)
        var_r = (_box(ref_gray * ref_gray, k) - mu_r * mu_r).clamp_min(0)
        rays = torch.from_numpy(pixel_rays(ref.intrinsics)).reshape(-1, 3)  # (HW, 3)
        depths = (1.0 / self._inv_depth).float()  # (D,)
        costs = []
        for src in sources:
            src_T_ref = src.city_T_cam.inverse() @ ref.city_T_cam
            R = torch.tensor(src_T_ref.rotation, dtype=torch.float32)
            tvec = torch.tensor(src_T_ref.translation, dtype=torch.float32)
            dirs = rays @ R.T  # (HW, 3)
            xyz = depths[:, None, None] * dirs[None] + tvec  # (D, HW, 3)
            z = xyz[..., 2]
            K = src.intrinsics
            sh, sw = src.size_hw
            in_front = z > 0.1
            z = z.clamp_min(0.1)
            gx = (2.0 * K.fx_px / sw) * xyz[..., 0] / z + (2.0 * K.cx_px / sw - 1.0)
            gy = (2.0 * K.fy_px / sh) * xyz[..., 1] / z + (2.0 * K.cy_px / sh - 1.0)
            gx = torch.where(in_front, gx, torch.full_like(gx, 3.0))
            grid = torch.stack([gx, gy], dim=-1).reshape(cfg.num_planes, h, w, 2)  # align_corners=False
            src_gray = _gray(src.image)
            src_in = torch.cat([src_gray, torch.ones_like(src_gray)], dim=1).expand(cfg.num_planes, 2, sh, sw)
            warped = F.grid_sample(src_in, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            wg, inside = warped[:, :1], warped[:, 1:]  # (D, 1, H, W) each
            stats = _box(torch.cat([wg, wg * wg, wg * ref_gray, (inside > 0.999).float()], dim=1), k)
            mu_w, var_w = stats[:, 0], (stats[:, 1] - stats[:, 0] ** 2).clamp_min(0)  # (D, H, W)
            cov = stats[:, 2] - mu_w * mu_r[0]
            ncc = cov / torch.sqrt(var_w * var_r[0] + 1e-8)
            valid = stats[:, 3] > 0.999
            costs.append(
                torch.where(valid, 1.0 - ncc.clamp(-1, 1), torch.full_like(ncc, math.inf))
            )  # (D, H, W)
        volume = torch.stack(costs)  # (S, D, H, W)
        keep = max(1, math.ceil(len(sources) / 2))
        best, _ = torch.sort(volume, dim=0)
        best = best[:keep]  # (keep, D, H, W)
        finite = torch.isfinite(best)
        agg = torch.where(finite, best, torch.zeros_like(best)).sum(0) / finite.sum(0).clamp_min(1)
        agg = torch.where(finite.any(0), agg, torch.full_like(agg, 4.0))  # (D, H, W)
        idx = agg.argmin(0)  # (H, W)
        c0 = agg.gather(0, idx[None])[0]
        cm = agg.gather(0, (idx - 1).clamp_min(0)[None])[0]
        cp = agg.gather(0, (idx + 1).clamp_max(cfg.num_planes - 1)[None])[0]
        denom = cm - 2 * c0 + cp
        interior = (idx > 0) & (idx < cfg.num_planes - 1) & (denom > 1e-6)
        offset = torch.where(interior, 0.5 * (cm - cp) / denom.clamp_min(1e-6), torch.zeros_like(c0)).clamp(
            -0.5, 0.5
        )
        step = float(self._inv_depth[1] - self._inv_depth[0])
        inv = self._inv_depth[0].float() + (idx.float() + offset) * step
        depth = 1.0 / inv.clamp_min(1e-6)
        # Confidence from the cost: photometric agreement at the winner times its uniqueness.
        planes = torch.arange(cfg.num_planes)[:, None, None]
        far = (planes - idx[None]).abs() > cfg.exclusion_planes
        runner_up = torch.where(far, agg, torch.full_like(agg, 4.0)).min(0).values
        ncc_best = 1.0 - c0
        photometric = torch.sigmoid((ncc_best - cfg.ncc_center) / cfg.ncc_width)
        uniqueness = ((runner_up - c0) / cfg.uniqueness_margin).clamp(0, 1)
        textured = (var_r[0, 0].sqrt() > cfg.min_texture) & interior & (c0 < 2.0)
        conf = torch.where(textured, photometric * uniqueness, torch.zeros_like(c0))
        return depth.numpy().astype(np.float32), conf.numpy().astype(np.float32)
