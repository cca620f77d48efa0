# The learning check: stereomamba-tiny on procedural pairs, on a CPU, in minutes; validation EPE
# at least halves from its value before training (tests/test_engine_learning.py, run with --runslow).
#   stereomamba train configs/tiny-synthetic.yaml --out runs/tiny
# Stops after 19 minutes at the latest (time_budget_s), validating and saving its last weights.
model_name: stereomamba-tiny
model:
  max_disp: 64
data:
  dataset: synthetic
  crop_size: [64, 96]
  batch_size: 4
  synthetic_train_size: 4000
  synthetic_val_size: 16
  synthetic_max_disp: 40.0
  val_size: [64, 128]
  color_augment: true
optim:
  lr: 1.0e-3
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 500
  pct_start: 0.1
train:
  seed: 0
  log_every: 10
  val_every: 50
  save_every: 100
  keep_checkpoints: 2
  time_budget_s: 1140
