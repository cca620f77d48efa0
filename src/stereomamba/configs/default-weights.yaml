# The bundled default weights (issue 8): a small StereoMamba trained only on procedural pairs, on a CPU.
# Reproduce with:
#   stereomamba train configs/default-weights.yaml --out runs/default-weights
# then continue with stages 2, 3 and 4 (configs/default-weights-stage{2,3,4}.yaml, in the README's order):
# the bundled weights are stage 4's step 4500.
# Design: a 96-px disparity range at 4x downsampling (24 cost levels) is what a 2-core CPU can train in an
# hour or two; real pairs with larger disparities are run with `--scale`. The procedural data covers the
# whole range with a mixed near/far distribution, and colour/asymmetric augmentation imitates real rigs.
model_name: stereomamba-tiny
model:
  max_disp: 96
  drop_path_rate: 0.0
data:
  dataset: synthetic
  crop_size: [128, 256]
  batch_size: 2
  synthetic_train_size: 100000
  synthetic_val_size: 16
  synthetic_max_disp: 80.0
  val_size: [128, 256]
  color_augment: true
  asymmetric_augment: true
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 4000
  pct_start: 0.05
train:
  seed: 0
  log_every: 10
  val_every: 250
  save_every: 250
  keep_checkpoints: 2
  time_budget_s: 4800
