"""The named presets of the perception model (`PRESETS`, `preset(name)`).

    paper: 7 cameras at 480x704, VoVNet-99, LSS at stride 8, 0.2 m prior voxels, 900 box / 100 map anchors.
    paper-16: the same with LSS at stride 16 (the lighter setting).
    tiny: the same code paths at CPU size (small ResNet, 64x96 images, a 32x32 BEV, few anchors), plus
        the perspective heatmap supervision in training.
    tiny-fine: `tiny` on a 64x64 BEV (1.6 m cells instead of 3.2 m) with the same 0.8 m prior voxels and
        one sparse stage fewer, so that a prior can say where a lane line is within a lane.
    small: the CPU preset (128x192 images, 1.6 m cells, wider heads), sized from measured step costs.

Each has the variants `<name>:no-prior` (camera only), `<name>:geometry` (prior without descriptors) and
`<name>:full` (= `<name>`, prior with descriptors).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from priormap.errors import InvalidArgument
from priormap_perception.model.config import (
    BackboneConfig,
    BevGridConfig,
    DecoderConfig,
    DetectionHeadConfig,
    FPNConfig,
    FusionConfig,
    LSSConfig,
    MapEncoderConfig,
    MapHeadConfig,
    ModelConfig,
    PerspectiveConfig,
)

MAP_DECODER_LAYERS = 6
"""Map decoder layers of `small` and `paper`, as SparseDrive's map head: the map probe (an exact prior,
camera blinded) learnt faster with each layer added (2, 4, 6), and faster again with per-vertex
refinement (`docs/results.md`, gate 1). `tiny`, the test model, keeps 2."""


def paper(stride: Literal[8, 16] = 8) -> ModelConfig:
    """The paper's configuration: 7 cameras, 480x704, VoVNet-99 (FCOS3D init), prior with descriptors."""
    name = "paper" if stride == 8 else "paper-16"
    mapping = MapHeadConfig(vertex_refinement=True)
    return ModelConfig(name=name, lss=LSSConfig(stride=stride), mapping=mapping)


def tiny() -> ModelConfig:
    """CPU-sized configuration with the same code paths (small ResNet, 64x96 images, 32x32 BEV).

    The head sizes follow the synthetic world's scenes, not only the CPU: a frame there holds about 27
    boxes within 50 m and about 12 map elements, so 96 box anchors (64 kept) and 32 polyline anchors
    leave every object a query; with 32 and 16 the matching ran out of queries. It trains with the
    perspective heatmap supervision, which gave the randomly initialised image path a better fit
    (`docs/experiments/`); `--set perspective.weight=0` trains without.
    """
    dims = 32
    decoder = DecoderConfig(
        embed_dims=dims, num_heads=4, num_groups=4, num_layers=2, ffn_ratio=2, dropout=0.0, attn_drop=0.0
    )
    return ModelConfig(
        name="tiny",
        image_hw=(64, 96),
        grid=BevGridConfig(size=32),
        backbone=BackboneConfig(
            arch="resnet",
            stage_channels=(16, 32, 64, 64),
            blocks_per_stage=(1, 1, 1, 1),
            stem_channels=(16, 16, 16),
        ),
        fpn=FPNConfig(channels=dims),
        lss=LSSConfig(stride=8, depth_range_m=(1.0, 60.0, 2.0), channels=16, mid_channels=32),
        map_encoder=MapEncoderConfig(
            voxel_m=(0.8, 0.8, 0.8),
            descriptor_dim=8,
            input_channels=8,
            stage_channels=(8, 16, 16),
            channels=16,
        ),
        fusion=FusionConfig(channels=32, stage_channels=(32, 32), blocks_per_stage=1, out_channels=dims),
        detection=DetectionHeadConfig(
            decoder=decoder,
            num_anchors=96,
            num_temporal=32,
            num_output=64,
            cls_threshold_to_reg=0.0,
            num_temp_dn_groups=0,
        ),
        mapping=MapHeadConfig(
            decoder=decoder,  # 2 layers keep the test model fast; the map probe uses 6 (`--set`)
            vertex_refinement=True,
            num_anchors=32,
            num_points=20,
            num_learnable_points=1,
            fixed_heights_m=(0.0, 1.0),
            num_output=32,
        ),
        perspective=PerspectiveConfig(weight=1.0),
    )


Variant = Literal["full", "geometry", "no-prior"]


def with_variant(config: ModelConfig, variant: Variant) -> ModelConfig:
    """`config` as the camera-only baseline, the geometry-only prior or the full prior."""
    if variant == "full":
        return config
    if variant == "no-prior":
        return dataclasses.replace(config, name=f"{config.name}:no-prior", map_encoder=None)
    if variant == "geometry":
        if config.map_encoder is None:
            raise InvalidArgument("variant", "the geometry variant needs a map encoder")
        encoder = dataclasses.replace(config.map_encoder, use_descriptor=False)
        return dataclasses.replace(config, name=f"{config.name}:geometry", map_encoder=encoder)
    raise InvalidArgument("variant", f"unknown variant {variant!r}")


def tiny_fine() -> ModelConfig:
    """`tiny` on a 64x64 BEV grid: 1.6 m cells, the prior's 0.8 m voxels reduced by 2 instead of 4.

    `tiny`'s 3.2 m cells are nearly a lane wide, so the map BEV can place a divider or a curb only to
    within a cell, while the mapping metric counts a polyline at 0.5-1.5 m Chamfer distance. Halving the
    cell keeps the voxel size (and so the sparse encoder's cost) and drops the last stride-2 stage. The
    paper's grid is finer still (0.8 m cells over 0.2 m voxels).
    """
    base = tiny()
    assert base.map_encoder is not None
    encoder = dataclasses.replace(base.map_encoder, stage_channels=base.map_encoder.stage_channels[:2])
    return dataclasses.replace(
        base, name="tiny-fine", grid=dataclasses.replace(base.grid, size=64), map_encoder=encoder
    )


def small() -> ModelConfig:
    """The CPU preset: 128x192 images, a 64x64 BEV (1.6 m cells), 0.8 m prior voxels, wider heads.

    Chosen from measured step costs on a 2-core CPU (one thread per process): at `tiny`'s 64x96 px a side
    camera has fx of about 79 px, so one pixel of ground contact is several metres of depth at 20 m and
    the 0.5-1 m detection thresholds are out of reach beyond 10-15 m; 128x192 doubles that. The heads get
    more queries than the world's frames hold elements (about 27 boxes within 50 m, up to 24 map
    elements), 64-d instances and three decoder layers.
    """
    dims = 64
    decoder = DecoderConfig(
        embed_dims=dims, num_heads=4, num_groups=4, num_layers=3, ffn_ratio=2, dropout=0.0, attn_drop=0.0
    )
    return ModelConfig(
        name="small",
        image_hw=(128, 192),
        grid=BevGridConfig(size=64),
        backbone=BackboneConfig(
            arch="resnet",
            stage_channels=(16, 32, 64, 64),
            blocks_per_stage=(1, 1, 1, 1),
            stem_channels=(16, 16, 16),
        ),
        fpn=FPNConfig(channels=dims),
        lss=LSSConfig(stride=8, depth_range_m=(1.0, 60.0, 1.0), channels=32, mid_channels=64),
        map_encoder=MapEncoderConfig(
            voxel_m=(0.8, 0.8, 0.8),
            descriptor_dim=8,
            input_channels=16,
            stage_channels=(16, 32),
            channels=32,
        ),
        fusion=FusionConfig(channels=64, stage_channels=(64, 64), blocks_per_stage=1, out_channels=dims),
        detection=DetectionHeadConfig(
            decoder=decoder,
            num_anchors=128,
            num_temporal=48,
            num_output=100,
            cls_threshold_to_reg=0.0,
            num_temp_dn_groups=0,
        ),
        mapping=MapHeadConfig(
            decoder=dataclasses.replace(decoder, num_layers=MAP_DECODER_LAYERS),
            vertex_refinement=True,
            num_anchors=64,
            num_points=20,
            num_learnable_points=1,
            fixed_heights_m=(0.0, 1.0),
            num_output=64,
        ),
        perspective=PerspectiveConfig(weight=1.0),
    )


PRESETS: dict[str, ModelConfig] = {
    "paper": paper(8),
    "paper-16": paper(16),
    "tiny": tiny(),
    "tiny-fine": tiny_fine(),
    "small": small(),
}


def preset(name: str) -> ModelConfig:
    """A preset by name: `paper`, `paper-16`, `tiny`, optionally with `:full`, `:geometry` or `:no-prior`.

    Raises:
        InvalidArgument: unknown preset or variant.
    """
    base, _, variant = name.partition(":")
    if base not in PRESETS:
        raise InvalidArgument("config", f"unknown preset {base!r}; known: {', '.join(PRESETS)}")
    if variant and variant not in ("full", "geometry", "no-prior"):
        raise InvalidArgument("config", f"unknown variant {variant!r}; known: full, geometry, no-prior")
    return with_variant(PRESETS[base], variant or "full")  # type: ignore[arg-type]  # checked just above
