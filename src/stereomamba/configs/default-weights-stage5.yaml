# An experiment on the default weights (issue 8), NOT bundled: a fifth stage from the stage-4
# weights (stage 4's step 4500, the bundled ones) on larger crops, 192x384 instead of 128x256
# (2.25x the pixels per step: more context around textureless regions, closer to the sizes at which
# real pairs are predicted). Run on 2026-12-16: 1400 steps in 64 min (2.6 s/step). Validation EPE on
# the 48 stage-4 pairs went 5.71 (start) -> 5.97 / 5.97 / 6.21 / 6.42 / 6.12 / 6.36 px at steps
# 250..1400, never better than the start; the held-out pairs and the real Motorcycle pair gave no
# clear gain either (README, weights/default/metrics.json). Reproduce with:
#   stereomamba train configs/default-weights-stage5.yaml --out runs/default-weights-stage5
model_name: stereomamba-tiny
model:
  max_disp: 96
  drop_path_rate: 0.0
data:
  dataset: synthetic
  crop_size: [192, 384]
  batch_size: 2
  synthetic_train_size: 100000
  synthetic_val_size: 48
  synthetic_max_disp: 80.0
  val_size: [128, 256]
  color_augment: true
  asymmetric_augment: true
optim:
  lr: 1.5e-4
  weight_decay: 1.0e-4
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 1400
  pct_start: 0.05
train:
  seed: 4
  init_weights: default  # the bundled weights
  log_every: 10
  val_every: 250
  save_every: 250
  keep_checkpoints: 8
  time_budget_s: 5400
