# Third stage of the bundled default weights (issue 8): continues from the stage-2 weights (the
# bundled ones before this stage) with a third, lower OneCycle; stage 2 was still improving at its end.
# Reproduce with:
#   stereomamba train configs/default-weights.yaml --out runs/default-weights
#   stereomamba train configs/default-weights-stage2.yaml --out runs/default-weights-stage2
#   cp -r runs/default-weights-stage2/checkpoints/step_002400 runs/default-weights-stage2-final
#   (or take the stage-2 weights bundled at commit 870fffd: src/stereomamba/weights/default)
#   stereomamba train configs/default-weights-stage3.yaml --out runs/default-weights-stage3
# then copy runs/default-weights-stage3/checkpoints/<last> to src/stereomamba/weights/default/.
# Same model, data and augmentation as stage 1; new training pairs (seed 2) so no pair is seen twice.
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
  lr: 2.5e-4
  weight_decay: 1.0e-4
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 2700
  pct_start: 0.05
train:
  seed: 2
  init_weights: runs/default-weights-stage2-final
  log_every: 10
  val_every: 300
  save_every: 300
  keep_checkpoints: 2
  time_budget_s: 4600
