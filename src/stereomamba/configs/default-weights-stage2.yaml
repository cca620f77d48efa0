# Second stage of the bundled default weights (issue 8): continues from the first stage's final
# checkpoint with a second, lower OneCycle (the first stage was still improving when its schedule ended).
# Reproduce with:
#   stereomamba train configs/default-weights.yaml --out runs/default-weights
#   stereomamba train configs/default-weights-stage2.yaml --out runs/default-weights-stage2
# then copy runs/default-weights-stage2/checkpoints/<best> to src/stereomamba/weights/default/.
# Same model, data and augmentation as stage 1; new training pairs (seed 1) so no pair is seen twice.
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
  lr: 5.0e-4
  weight_decay: 1.0e-4
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 2400
  pct_start: 0.05
train:
  seed: 1
  init_weights: runs/default-weights/checkpoints/step_004000
  log_every: 10
  val_every: 200
  save_every: 200
  keep_checkpoints: 2
  time_budget_s: 3000
