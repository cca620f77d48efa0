model:
  architecture: stereomamba
  max_disp: 96
  mean:
  - 0.485
  - 0.456
  - 0.406
  std:
  - 0.229
  - 0.224
  - 0.225
  patch_size: 4
  depths:
  - 1
  - 1
  - 2
  - 1
  dims:
  - 16
  - 32
  - 64
  - 128
  d_state: 1
  ssm_ratio: 2.0
  mlp_ratio: 2.0
  drop_path_rate: 0.0
  fusion: mff
  fusion_channels: 64
  fusion_branch_channels: 128
  fusion_shared_upsample: true
  feature_batchnorm: false
  cross_attention: true
  cross_d_model: 32
  cross_d_state: 16
  cross_headdim: 16
  cross_expand: 2
  cross_d_conv: 4
  cross_chunk_size: 256
  cross_patch_size: 4
  right_view_skips_conv: false
  num_groups: 8
  concat_channels: 0
  agg_channels: 8
  num_hourglasses: 3
  pad_mode: replicate
  sgbm_mode: sgbm_3way
  sgbm_block_size: 5
  sgbm_min_disparity: 0
  sgbm_p1: 0
  sgbm_p2: 0
  sgbm_uniqueness_ratio: 10
  sgbm_speckle_window_size: 100
  sgbm_speckle_range: 2
  sgbm_disp12_max_diff: 1
  sgbm_pre_filter_cap: 63
data:
  dataset: synthetic
  root: ''
  train_split: train
  val_split: val
  crop_size:
  - 128
  - 256
  batch_size: 2
  val_batch_size: 1
  num_workers: 0
  color_augment: true
  asymmetric_augment: true
  synthetic_train_size: 100000
  synthetic_val_size: 48
  synthetic_max_disp: 80.0
  val_size:
  - 128
  - 256
  synthetic_val_seed: 1000003
  val_max_pairs: 0
optim:
  name: adamw
  lr: 0.0002
  betas:
  - 0.9
  - 0.999
  weight_decay: 0.0001
  grad_clip: 1.0
schedule:
  name: onecycle
  epochs: 40
  max_steps: 5000
  pct_start: 0.05
loss:
  weights:
  - 0.5
  - 0.5
  - 0.7
  - 1.0
train:
  seed: 3
  amp: none
  log_every: 10
  val_every: 500
  save_every: 500
  deterministic: true
  on_nonfinite: stop
  init_weights: src/stereomamba/weights/default
  device: auto
  time_budget_s: 7000.0
  stop_after_steps: 0
  keep_checkpoints: 2
  freeze_bn: false
  sync_bn: false
  val_at_start: true
  val_images: 1
  progress: true
eval:
  protocol: disparity
  max_disp: 192.0
  min_gt_fraction: 0.1
model_name: stereomamba-tiny
