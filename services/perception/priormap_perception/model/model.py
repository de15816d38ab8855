"""The perception model: multi-view images and a prior-map patch -> 3D boxes and map polylines.

    lift:   images -> backbone -> FPN (strides 4-32) -> depth distributions x context (LSS)
    splat:  frustum -> camera BEV (B, C, S, S); prior patch -> voxels -> sparse 3D net -> map BEV
    fuse:   concat -> 3x3 Conv-BN-ReLU -> light ResNet + FPN -> fused BEV
    decode: SparseDrive heads, each layer aggregating from the fused BEV, then from the image features
    (training only, when weighted: per-camera heatmaps of the projected box centres from one FPN level,
    and a map segmentation of the fused BEV)

Notation:
    B: batch size; N: cameras; H, W: input size; S: BEV cells per side; E: embed dims.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from priormap_perception.model.anchors import default_box_anchors, polyline_anchors
from priormap_perception.model.backbones import LoadReport, build_backbone, load_backbone_checkpoint
from priormap_perception.model.bev_segmentation import BevSegmentationHead
from priormap_perception.model.config import ModelConfig
from priormap_perception.model.deform import Cameras
from priormap_perception.model.denoising import DenoisingQueries
from priormap_perception.model.fpn import FPN, unit_scale
from priormap_perception.model.fusion import BevFuser
from priormap_perception.model.heads.detection import (
    DetectionHead,
    DetectionOutput,
    FrameContext,
    InstanceMemory,
)
from priormap_perception.model.heads.mapping import MapHead, MapOutput
from priormap_perception.model.lss import LiftSplat, PoolPlan
from priormap_perception.model.perspective import PerspectiveHead

LOG = logging.getLogger(__name__)
LEVEL_OF_STRIDE = {4: 0, 8: 1, 16: 2, 32: 3}


@contextlib.contextmanager
def _own_stream(offset: int) -> Iterator[None]:
    """Run the block on a CPU random stream of its own (seeded from torch's seed and `offset`).

    The global stream is left where it was, whatever the block draws.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed((torch.initial_seed() + offset) % (1 << 63))
        yield


@dataclass(frozen=True, eq=False)
class ModelInputs:
    """One batch as the model reads it (build with `from_batch`).

    Attributes:
        images: (B, N, 3, H, W) uint8 RGB (or float on the 0-255 scale).
        intrinsics: (B, N, 3, 3) of these images.
        ego_T_cam: (B, N, 4, 4) camera-to-(augmented) ego.
        prior_points: (B, P, 3 + F) prior points in the (augmented) ego frame, or None for no prior.
        prior_mask: (B, P) bool, or None.
        frame: times and poses for the temporal instance bank.
    """

    images: Tensor
    intrinsics: Tensor
    ego_T_cam: Tensor
    prior_points: Tensor | None
    prior_mask: Tensor | None
    frame: FrameContext

    @classmethod
    def from_batch(
        cls,
        batch: object,
        device: torch.device | str = "cpu",
        continues: Tensor | None = None,
    ) -> ModelInputs:
        """From a `priormap.data.dataset.Batch`.

        `continues` (B,) marks rows that follow the previous batch.
        """
        from priormap.data.dataset import Batch

        if not isinstance(batch, Batch):
            raise TypeError(f"expected a Batch, got {type(batch).__name__}")
        b = batch.images.shape[0]
        flags = torch.zeros(b, dtype=torch.bool) if continues is None else continues
        frame = FrameContext(
            batch.timestamps_ns.to(device),
            batch.city_T_ego.to(device),
            batch.aug_T_ego.to(device),
            flags.to(device),
        )
        return cls(
            images=batch.images.to(device),
            intrinsics=batch.intrinsics.to(device),
            ego_T_cam=batch.ego_T_cam.to(device),
            prior_points=None if batch.prior_points is None else batch.prior_points.to(device),
            prior_mask=None if batch.prior_mask is None else batch.prior_mask.to(device),
            frame=frame,
        )


@dataclass(frozen=True, eq=False)
class ModelOutput:
    """Everything one forward pass produces.

    Attributes:
        detection: per-layer box predictions.
        mapping: per-layer polyline predictions.
        depth_probs: (B, N, D, h, w) LSS depth distributions (for the depth loss).
        camera_bev: (B, C, S, S).
        map_bev: (B, Cm, S, S), or None for the camera-only model.
        fused_bev: (B, E, S, S).
        memory: instances to pass to the next frame of the same streams.
        heatmap_logits: (B, N, K, h, w) perspective heatmap logits in training, else None.
        segmentation_logits: (B, C, S, S) BEV map segmentation logits in training, else None.
    """

    detection: DetectionOutput
    mapping: MapOutput
    depth_probs: Tensor
    camera_bev: Tensor
    map_bev: Tensor | None
    fused_bev: Tensor
    memory: InstanceMemory
    heatmap_logits: Tensor | None = None
    segmentation_logits: Tensor | None = None


class PerceptionModel(nn.Module):
    """Camera-map BEV fusion with SparseDrive-style detection and mapping heads."""

    def __init__(
        self, config: ModelConfig, box_anchors: Tensor | None = None, map_anchors: Tensor | None = None
    ) -> None:
        """Build the model.

        Args:
            config: the whole configuration (e.g. `preset("tiny")`).
            box_anchors: (A, 11) k-means anchors (`anchors.box_anchors_from_centres`); default: a spiral.
            map_anchors: (Q, K, 2) polyline anchors; default: a grid over the mapping region.
        """
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config.backbone)
        self.backbone_load_report: LoadReport | None = None
        if config.backbone.checkpoint:
            self.backbone_load_report = load_backbone_checkpoint(self.backbone, config.backbone.checkpoint)
            report = self.backbone_load_report
            LOG.info(
                "backbone %s: %d loaded, %d missing, %d unexpected, %d mismatched",
                config.backbone.checkpoint,
                len(report.loaded),
                len(report.missing),
                len(report.unexpected),
                len(report.mismatched),
            )
        self.fpn = FPN(self.backbone.out_channels, config.fpn)
        self.lss_level = LEVEL_OF_STRIDE[config.lss.stride]
        self.lift_splat = LiftSplat(config.fpn.channels, config.lss, config.grid, config.image_hw)
        # The map encoder exists only with a prior, and the fuser's input width depends on it. Both draw
        # their initial weights from streams of their own, so that the modules built after them (the
        # heads) start from the same weights with and without a prior, and the fuser gives the map
        # channels zero weights (`BevFuser`): the model with a prior starts as the same function as the
        # camera-only model of its seed. Rows of an ablation that share a seed then differ by the prior
        # alone, not by another draw of the heads.
        self.map_encoder = None
        if config.map_encoder is not None:
            from priormap_perception.model.map_encoder import MapEncoder  # spconv only where a prior is used

            with _own_stream(1):
                self.map_encoder = MapEncoder(config.map_encoder, config.grid)
        map_channels = 0 if config.map_encoder is None else config.map_encoder.channels
        with _own_stream(2):
            self.fuser = BevFuser(config.lss.channels, map_channels, config.fusion)
        det, mp = config.detection, config.mapping
        if box_anchors is None:
            box_anchors = torch.from_numpy(default_box_anchors(det.num_anchors, det.range_m))
        if map_anchors is None:
            map_anchors = torch.from_numpy(polyline_anchors(mp.num_anchors, mp.num_points, mp.roi_m))
        self.detection = DetectionHead(det, config.grid, 4, box_anchors)
        self.mapping = MapHead(mp, config.grid, 4, map_anchors)
        self.perspective = None
        if config.perspective.weight > 0:
            self.perspective = PerspectiveHead(config.fpn.channels, det.num_classes)
        self.bev_segmentation = None
        if config.bev_segmentation.weight > 0:
            self.bev_segmentation = BevSegmentationHead(config.fusion.out_channels, mp.num_classes)
        self.register_buffer("image_mean", torch.tensor(config.image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(config.image_std).view(1, 3, 1, 1), persistent=False)

    image_mean: Tensor
    image_std: Tensor

    def train(self, mode: bool = True) -> PerceptionModel:
        """Training mode; a pretrained backbone keeps its BatchNorm statistics when `norm_eval`."""
        super().train(mode)
        if mode and self.config.backbone.norm_eval:
            for module in self.backbone.modules():
                if isinstance(module, nn.BatchNorm2d):
                    module.eval()
        return self

    def encode_images(self, images: Tensor) -> list[Tensor]:
        """(B, N, 3, H, W) -> 4 FPN levels, each (B, N, E, H / s, W / s)."""
        B, N = images.shape[:2]
        x = images.flatten(0, 1).to(self.image_mean.dtype)  # (B N, 3, H, W)
        x = (x - self.image_mean) / self.image_std
        levels = [f.view(B, N, *f.shape[1:]) for f in self.fpn(self.backbone(x))]  # (B, N, E, h, w) each
        return unit_scale(levels) if self.config.fpn.unit_scale else levels

    def forward(
        self,
        inputs: ModelInputs,
        memory: InstanceMemory | None = None,
        plan: PoolPlan | None = None,
        dn: DenoisingQueries | None = None,
    ) -> ModelOutput:
        """Run the model.

        Args:
            inputs: images, calibration, prior patch and frame context.
            memory: the previous frame's instances (None at the start of a stream).
            plan: a precomputed LSS pooling plan for fixed calibration, or None.
            dn: box-denoising queries (training only; `denoising.make_denoising`).

        Returns:
            All outputs; decode with `priormap_perception.model.decode`.
        """
        B = inputs.images.shape[0]
        pv = self.encode_images(inputs.images)  # lift
        camera_bev, depth = self.lift_splat(
            pv[self.lss_level], inputs.intrinsics, inputs.ego_T_cam, plan
        )  # splat
        map_bev = None
        if self.map_encoder is not None:
            map_bev = self.map_encoder(inputs.prior_points, inputs.prior_mask, B)
        bev = self.fuser(camera_bev, map_bev)  # fuse
        cameras = Cameras(inputs.intrinsics, inputs.ego_T_cam, self.config.image_hw)
        detection, new_memory = self.detection(bev, pv, cameras, inputs.frame, memory, dn)  # decode
        mapping = self.mapping(bev, pv, cameras)
        heatmap = segmentation = None
        if self.perspective is not None and self.training:  # training signals only
            heatmap = self.perspective(pv[LEVEL_OF_STRIDE[self.config.perspective.stride]])
        if self.bev_segmentation is not None and self.training:
            segmentation = self.bev_segmentation(bev)
        return ModelOutput(
            detection, mapping, depth, camera_bev, map_bev, bev, new_memory, heatmap, segmentation
        )
