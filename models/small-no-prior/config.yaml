name: small:no-prior+bev_segmentation.weight=1.0
num_cameras: 7
image_hw:
- 128
- 192
image_mean:
- 123.675
- 116.28
- 103.53
image_std:
- 58.395
- 57.12
- 57.375
grid:
  x_range_m:
  - -51.2
  - 51.2
  y_range_m:
  - -51.2
  - 51.2
  z_range_m:
  - -5.0
  - 3.0
  size: 64
backbone:
  arch: resnet
  stem_channels:
  - 16
  - 16
  - 16
  stage_channels:
  - 16
  - 32
  - 64
  - 64
  stage_out_channels:
  - 256
  - 512
  - 768
  - 1024
  layers_per_block: 5
  blocks_per_stage:
  - 1
  - 1
  - 1
  - 1
  resnet_block: basic
  frozen_stages: -1
  norm_eval: false
  checkpoint: ''
fpn:
  channels: 64
  unit_scale: false
lss:
  stride: 8
  depth_range_m:
  - 1.0
  - 60.0
  - 1.0
  channels: 32
  mid_channels: 64
  depth_loss_weight: 0.15
  pool_chunk: 262144
map_encoder: null
fusion:
  channels: 64
  stage_channels:
  - 64
  - 64
  blocks_per_stage: 1
  out_channels: 64
detection:
  decoder:
    embed_dims: 64
    num_heads: 4
    num_groups: 4
    num_layers: 3
    ffn_ratio: 2
    dropout: 0.0
    attn_drop: 0.0
  num_anchors: 128
  num_temporal: 48
  confidence_decay: 0.6
  max_time_interval_s: 2.0
  num_classes: 26
  num_learnable_points: 6
  fixed_point_scale: 0.45
  range_m: 50.0
  num_output: 100
  cls_weight: 2.0
  box_weight: 0.25
  match_cls_weight: 2.0
  match_box_weight: 0.25
  cls_threshold_to_reg: 0.0
  num_dn_groups: 5
  max_dn_gt: 32
  num_temp_dn_groups: 0
  dn_noise_scale:
  - 2.0
  - 2.0
  - 2.0
  - 0.5
  - 0.5
  - 0.5
  - 0.5
  - 0.5
  - 0.5
  - 0.5
  num_proposals: 0
  proposal_weight: 1.0
  proposal_min_sigma_cells: 1.0
mapping:
  decoder:
    embed_dims: 64
    num_heads: 4
    num_groups: 4
    num_layers: 6
    ffn_ratio: 2
    dropout: 0.0
    attn_drop: 0.0
  num_anchors: 64
  num_points: 20
  num_classes: 3
  roi_m:
  - 30.0
  - 15.0
  num_learnable_points: 1
  fixed_heights_m:
  - 0.0
  - 1.0
  ground_height_m: 0.0
  num_output: 64
  cls_weight: 1.0
  line_weight: 10.0
  line_beta: 0.01
  vertex_refinement: true
grid_mask:
  prob: 0.7
  ratio: 0.5
  point_period_m:
  - 1.0
  - 20.0
  prior_drop_prob: 0.0
  prior_drive_drop_prob: 0.0
perspective:
  weight: 1.0
  stride: 8
  min_sigma_cells: 0.5
  min_depth_m: 1.0
bev_segmentation:
  weight: 1.0
  half_width_cells: 0.75
