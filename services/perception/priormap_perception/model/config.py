"""Typed configuration of the perception model: one frozen dataclass per module.

The named presets are in `presets`; reading, writing and overriding configurations in `config_io`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from priormap.errors import InvalidArgument


@dataclass(frozen=True)
class BevGridConfig:
    """The shared BEV grid in the (augmented) ego frame; rows index y, columns index x.

    Attributes:
        x_range_m: (min, max) along ego x (forward).
        y_range_m: (min, max) along ego y (left).
        z_range_m: (min, max) height kept when lifting camera features (one z bin).
        size: cells per side (128 in the paper: 0.8 m cells over +-51.2 m).
    """

    x_range_m: tuple[float, float] = (-51.2, 51.2)
    y_range_m: tuple[float, float] = (-51.2, 51.2)
    z_range_m: tuple[float, float] = (-5.0, 3.0)
    size: int = 128

    @property
    def cell_m(self) -> tuple[float, float]:
        """Cell edge along x and y."""
        return (
            (self.x_range_m[1] - self.x_range_m[0]) / self.size,
            (self.y_range_m[1] - self.y_range_m[0]) / self.size,
        )


@dataclass(frozen=True)
class BackboneConfig:
    """Image backbone.

    Attributes:
        arch: "vovnet" (VoVNetV2 with eSE, the FCOS3D-pretrained detector backbone) or "resnet".
        stem_channels: VoVNet stem widths (3 convs).
        stage_channels: VoVNet per-stage conv width / ResNet per-stage base width.
        stage_out_channels: VoVNet per-stage output width (ResNet: derived from the block type).
        layers_per_block: VoVNet convs per OSA module.
        blocks_per_stage: OSA modules (VoVNet) or residual blocks (ResNet) per stage.
        resnet_block: "basic" (ResNet-18/34) or "bottleneck" (ResNet-50/101).
        frozen_stages: stages (stem = 0) whose weights are not trained.
        norm_eval: keep BatchNorm statistics frozen in training (the usual setting with pretrained weights).
        checkpoint: local path of pretrained weights, or "" for random initialisation.
    """

    arch: Literal["vovnet", "resnet"] = "vovnet"
    stem_channels: tuple[int, int, int] = (64, 64, 128)
    stage_channels: tuple[int, int, int, int] = (128, 160, 192, 224)
    stage_out_channels: tuple[int, int, int, int] = (256, 512, 768, 1024)
    layers_per_block: int = 5
    blocks_per_stage: tuple[int, int, int, int] = (1, 3, 9, 3)
    resnet_block: Literal["basic", "bottleneck"] = "basic"
    frozen_stages: int = -1
    norm_eval: bool = False
    checkpoint: str = ""


@dataclass(frozen=True)
class FPNConfig:
    """Feature pyramid over backbone strides 4, 8, 16, 32.

    Attributes:
        channels: output width of every level.
        unit_scale: divide the whole pyramid of each frame by its root-mean-square (over levels, cameras,
            channels and pixels; not differentiated), so the image features the heads sample start and
            stay at the scale of their layer-normed instance features (see `fpn.unit_scale`).
    """

    channels: int = 256
    unit_scale: bool = False


@dataclass(frozen=True)
class LSSConfig:
    """Lift-splat view transform (BEVDepth-style depth supervision).

    Attributes:
        stride: FPN level the depth net reads (8, or 16 for the larger setting).
        depth_range_m: (min, max, step) of the depth bins (1-60 m in 0.5 m: 118 bins).
        channels: camera BEV width.
        mid_channels: width of the depth net's hidden convs.
        depth_loss_weight: weight of the LiDAR depth loss.
        pool_chunk: frustum points pooled per chunk (bounds the (points, C) product in memory).
    """

    stride: Literal[8, 16] = 8
    depth_range_m: tuple[float, float, float] = (1.0, 60.0, 0.5)
    channels: int = 80
    mid_channels: int = 256
    depth_loss_weight: float = 0.15
    pool_chunk: int = 1 << 18

    @property
    def num_bins(self) -> int:
        """D."""
        lo, hi, step = self.depth_range_m
        return math.floor((hi - lo) / step + 1e-6)


@dataclass(frozen=True)
class MapEncoderConfig:
    """Prior-patch voxelisation and SECOND-style sparse encoder.

    Attributes:
        voxel_m: voxel edge (x, y, z); the prior map is stored at 0.2 m.
        z_range_m: heights kept.
        use_descriptor: feed the D-d descriptor (False: the geometry-only variant).
        descriptor_dim: D of the prior patch.
        use_traversal_count: feed log(1 + the traversals that saw a point): a merged layer's voxel
            count, 1 for a traversal's own point; a voxel seen by 50 drives then differs from one
            seen once.
        input_channels: width of the per-voxel input MLP output.
        stage_channels: width of each sparse stage; every stage after the first starts with a stride-2
            sparse conv, so the BEV stride is 2 ** (len - 1).
        blocks_per_stage: submanifold residual blocks per stage.
        channels: map BEV width.
    """

    voxel_m: tuple[float, float, float] = (0.2, 0.2, 0.2)
    z_range_m: tuple[float, float] = (-3.0, 5.0)
    use_descriptor: bool = True
    descriptor_dim: int = 64
    use_traversal_count: bool = False
    input_channels: int = 16
    stage_channels: tuple[int, ...] = (16, 32, 64)
    blocks_per_stage: int = 1
    channels: int = 128

    @property
    def point_channels(self) -> int:
        """Per-point features after xyz: confidence, RGB, (optionally) the traversal count and descriptor."""
        return 1 + 3 + int(self.use_traversal_count) + (self.descriptor_dim if self.use_descriptor else 0)


@dataclass(frozen=True)
class FusionConfig:
    """Camera-map BEV fusion: concat, 3x3 Conv-BN-ReLU, light ResNet stages and an FPN back to full size.

    Attributes:
        channels: width after the fusing conv.
        stage_channels: ResNet BEV stages (the first at stride 1, the others at stride 2 each).
        blocks_per_stage: basic blocks per stage.
        out_channels: fused BEV width (the heads' embed dims).
    """

    channels: int = 256
    stage_channels: tuple[int, ...] = (128, 256, 512)
    blocks_per_stage: int = 2
    out_channels: int = 256


@dataclass(frozen=True)
class DecoderConfig:
    """A SparseDrive-style sparse decoder (shared by the detection and map heads).

    Attributes:
        embed_dims: instance feature width (must equal the fused BEV and FPN widths).
        num_heads: attention heads.
        num_groups: deformable aggregation weight groups.
        num_layers: decoder layers (each ends with a refinement and a loss).
        ffn_ratio: FFN hidden width / embed_dims.
        dropout: attention / FFN dropout.
        attn_drop: deformable-weight dropout in training (whole sampling points).
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_groups: int = 8
    num_layers: int = 6
    ffn_ratio: int = 4
    dropout: float = 0.1
    attn_drop: float = 0.15


@dataclass(frozen=True)
class DetectionHeadConfig:
    """Box head (Sparse4D/SparseDrive).

    Attributes:
        decoder: decoder settings.
        num_anchors: box anchors (k-means of training box centres).
        num_temporal: instances carried to the next frame by the instance bank (0: none).
        confidence_decay: decay of a carried instance's confidence per frame.
        max_time_interval_s: older memory is dropped.
        num_classes: detection classes (26 AV2 categories).
        num_learnable_points: learnable key points per box (plus 7 fixed).
        fixed_point_scale: fixed key points at +-scale x size along each axis.
        range_m: detection radius (targets beyond it are ignored).
        num_output: boxes kept by top-k decoding.
        cls_weight, box_weight: loss weights (focal, L1).
        match_cls_weight, match_box_weight: Hungarian cost weights.
        cls_threshold_to_reg: matched predictions regress only above this max class probability.
        cls_target: what a matched query's class is trained towards: `one` (SparseDrive: 1, focal loss)
            or `centerness` (its box's exp(-|dxyz|), varifocal loss), so that the class score itself
            ranks the boxes near an object by how well they are placed.
        num_dn_groups: query-denoising groups in training (0: none; `denoising` explains them).
        max_dn_gt: boxes per sample and group that get denoising copies.
        num_temp_dn_groups: denoising groups carried to the next frame in sequential training (Sparse4Dv3's
            temporal denoising; at most `num_dn_groups` are).
        dn_noise_scale: noise scale of the 10 encoded box dims (x, y, z in metres; log sizes, sin, cos,
            vx, vy).
        num_proposals: of the `num_anchors` queries, this many are placed each frame at the peaks of a BEV
            centre heatmap (`proposals`); the rest keep learnt anchors. 0: all anchors are learnt.
        proposal_weight: weight of the heatmap's Gaussian focal loss.
        proposal_min_sigma_cells: the heatmap targets' smallest Gaussian sigma, in BEV cells.
    """

    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    num_anchors: int = 900
    num_temporal: int = 600
    confidence_decay: float = 0.6
    max_time_interval_s: float = 2.0
    num_classes: int = 26
    num_learnable_points: int = 6
    fixed_point_scale: float = 0.45
    range_m: float = 50.0
    num_output: int = 300
    cls_weight: float = 2.0
    box_weight: float = 0.25
    match_cls_weight: float = 2.0
    match_box_weight: float = 0.25
    cls_threshold_to_reg: float = 0.05
    cls_target: Literal["one", "centerness"] = "one"
    num_dn_groups: int = 5
    max_dn_gt: int = 32
    num_temp_dn_groups: int = 3
    dn_noise_scale: tuple[float, ...] = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
    num_proposals: int = 0
    proposal_weight: float = 1.0
    proposal_min_sigma_cells: float = 1.0

    def __post_init__(self) -> None:
        if self.cls_target not in ("one", "centerness"):
            raise InvalidArgument("cls_target", f"must be 'one' or 'centerness', got {self.cls_target!r}")
        if not 0 <= self.num_proposals <= self.num_anchors:
            raise InvalidArgument("num_proposals", f"must be in [0, num_anchors], got {self.num_proposals}")
        if self.proposal_weight < 0:
            raise InvalidArgument("proposal_weight", f"must be >= 0, got {self.proposal_weight}")
        if self.proposal_min_sigma_cells <= 0:
            raise InvalidArgument(
                "proposal_min_sigma_cells", f"must be > 0, got {self.proposal_min_sigma_cells}"
            )
        if len(self.dn_noise_scale) != 10:
            raise InvalidArgument("dn_noise_scale", f"needs 10 values, got {len(self.dn_noise_scale)}")
        if self.num_dn_groups < 0 or self.max_dn_gt < 0:
            raise InvalidArgument("num_dn_groups", "denoising groups and boxes must be >= 0")
        if self.num_temp_dn_groups < 0:
            raise InvalidArgument("num_temp_dn_groups", f"must be >= 0, got {self.num_temp_dn_groups}")


@dataclass(frozen=True)
class MapHeadConfig:
    """Polyline head.

    Attributes:
        decoder: decoder settings.
        num_anchors: polyline anchors.
        num_points: points per polyline.
        num_classes: divider / boundary / ped_crossing (`MAP_CLASSES` order).
        roi_m: (x half-range, y half-range) of the mapping region (x +-30 m, y +-15 m).
        num_learnable_points: learnable offsets per polyline point.
        fixed_heights_m: heights (above `ground_height_m`) sampled in the images.
        ground_height_m: ground height in the ego frame (AV2's ego origin is near the ground).
        num_output: polylines kept by top-k decoding.
        cls_weight, line_weight, line_beta: loss weights (focal, smooth L1 on roi-normalised points).
        vertex_refinement: each vertex also regresses its own offset from the BEV under it
            (`heads.mapping.VertexRefinement`); off: SparseDrive's instance-level refinement only.
    """

    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    num_anchors: int = 100
    num_points: int = 20
    num_classes: int = 3
    roi_m: tuple[float, float] = (30.0, 15.0)
    num_learnable_points: int = 3
    fixed_heights_m: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0)
    ground_height_m: float = 0.0
    num_output: int = 100
    cls_weight: float = 1.0
    line_weight: float = 10.0
    line_beta: float = 0.01
    vertex_refinement: bool = False


@dataclass(frozen=True)
class PerspectiveConfig:
    """Auxiliary perspective supervision: per-camera class heatmaps of the projected box centres.

    A training-only dense signal for the image path (as 2D auxiliary heads in camera 3D detectors):
    every labelled box puts a Gaussian peak, the size of its projected extent, at the pixel of its
    projected centre in each camera that sees that centre. The head is not built while `weight` is 0.

    Attributes:
        weight: loss weight (0: off, no head).
        stride: FPN level the head reads.
        min_sigma_cells: smallest Gaussian sigma, in cells of that level.
        min_depth_m: centres nearer to a camera than this give no peak.
    """

    weight: float = 0.0
    stride: Literal[4, 8, 16, 32] = 8
    min_sigma_cells: float = 0.5
    min_depth_m: float = 1.0

    def __post_init__(self) -> None:
        if self.weight < 0 or self.min_sigma_cells <= 0 or self.min_depth_m <= 0:
            raise InvalidArgument("perspective", "weight must be >= 0, min sigma and min depth > 0")


@dataclass(frozen=True)
class BevSegmentationConfig:
    """Auxiliary BEV map segmentation in training (`bev_segmentation`); no head while `weight` is 0.

    Attributes:
        weight: loss weight (0: off, no head).
        half_width_cells: a cell is labelled with an element whose nearest segment passes within this
            many cell edges of its centre.
    """

    weight: float = 0.0
    half_width_cells: float = 0.75

    def __post_init__(self) -> None:
        if self.weight < 0 or self.half_width_cells <= 0:
            raise InvalidArgument("bev_segmentation", "weight must be >= 0 and the half width > 0")


@dataclass(frozen=True)
class GridMaskConfig:
    """Image and prior-point grid masking in training (DualViewMapDet's GridMask / GridMaskPcl).

    Attributes:
        prob: probability of masking a batch.
        ratio: fraction of each image period that is masked.
        point_period_m: (min, max) period of the point stripes.
        prior_drop_prob: probability that a sample's whole prior is removed (our addition: a vehicle also
            drives where the map has no tile, and a model that always had a prior may lean on it).
        prior_drive_drop_prob: probability that each earlier drive of a sample's prior is left out, drawn
            anew every epoch, one drive always kept (our addition: a training sample's patch is otherwise
            the same every epoch, and its drives' reconstruction errors can be learnt by heart). The
            dataset applies it, since only it knows which drive a point came from.
    """

    prob: float = 0.7
    ratio: float = 0.5
    point_period_m: tuple[float, float] = (1.0, 20.0)
    prior_drop_prob: float = 0.0
    prior_drive_drop_prob: float = 0.0

    def __post_init__(self) -> None:
        for name in ("prob", "ratio", "prior_drop_prob", "prior_drive_drop_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InvalidArgument(f"grid_mask.{name}", f"must be in [0, 1], got {value}")


@dataclass(frozen=True)
class ModelConfig:
    """The whole model.

    Attributes:
        name: preset name (recorded in checkpoints).
        num_cameras: cameras per sample.
        image_hw: network input size.
        image_mean, image_std: RGB normalisation (0-255 scale).
        grid: the BEV grid.
        backbone, fpn, lss: camera branch.
        map_encoder: prior branch, or None for the camera-only model.
        fusion: BEV fusion.
        detection, mapping: heads.
        grid_mask: training-time masking.
        perspective: auxiliary perspective heatmap supervision (off while its weight is 0).
        bev_segmentation: auxiliary BEV map segmentation (off while its weight is 0).
    """

    name: str = "paper"
    num_cameras: int = 7
    image_hw: tuple[int, int] = (480, 704)
    image_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    image_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    grid: BevGridConfig = field(default_factory=BevGridConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    fpn: FPNConfig = field(default_factory=FPNConfig)
    lss: LSSConfig = field(default_factory=LSSConfig)
    map_encoder: MapEncoderConfig | None = field(default_factory=MapEncoderConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    detection: DetectionHeadConfig = field(default_factory=DetectionHeadConfig)
    mapping: MapHeadConfig = field(default_factory=MapHeadConfig)
    grid_mask: GridMaskConfig = field(default_factory=GridMaskConfig)
    perspective: PerspectiveConfig = field(default_factory=PerspectiveConfig)
    bev_segmentation: BevSegmentationConfig = field(default_factory=BevSegmentationConfig)

    def __post_init__(self) -> None:
        dims = {
            self.fpn.channels,
            self.fusion.out_channels,
            self.detection.decoder.embed_dims,
            self.mapping.decoder.embed_dims,
        }
        if len(dims) != 1:
            raise InvalidArgument(
                "config", f"FPN, fused BEV and decoder widths must agree, got {sorted(dims)}"
            )
        if self.map_encoder is not None:
            stride = 2 ** (len(self.map_encoder.stage_channels) - 1)
            span = self.grid.x_range_m[1] - self.grid.x_range_m[0]
            cells = round(span / self.map_encoder.voxel_m[0])
            if cells != self.grid.size * stride:
                raise InvalidArgument(
                    "map_encoder",
                    f"{cells} voxels / stride {stride} do not give the {self.grid.size} BEV grid",
                )
        h, w = self.image_hw
        if h % 32 or w % 32:
            raise InvalidArgument("image_hw", f"{self.image_hw} must be multiples of 32")
