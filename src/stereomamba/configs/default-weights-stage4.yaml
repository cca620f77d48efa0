# Fourth stage of the bundled default weights (issue 8): continues from the stage-3 weights (the
# bundled ones before this stage, stage 3's step 1200) with a fourth OneCycle. The training step got
# faster in between (issue 4): 5000 steps took 96 min here (1.15 s/step), stage 3's 2375 took 77.
# Reproduce with the first three stages (README), then:
#   stereomamba train configs/default-weights-stage4.yaml --out runs/default-weights-stage4
# and copy the checkpoint that runs/default-weights-stage4/checkpoints/best names (step_004500 in
# the run that made the bundled weights) to src/stereomamba/weights/default/.
# Same model, data and augmentation as the earlier stages; new training pairs (seed 3) so no pair
# is seen twice. Validation on 48 pairs (the first 16 are the earlier stages' validation set): the
# 16-pair figure wandered by ±0.2 px between neighbouring checkpoints in stage 3.
model_name: stereomamba-tiny
model:
  max_disp: 96
  drop_path_rate: 0.0
data:
  dataset: synthetic
  crop_size: [128, 256]
  batch_size: 2
  synthetic_train_size: 100000
  synthetic_val_size: 48
  synthetic_max_disp: 80.0
  val_size: [128, 256]
  color_augment: true
  asymmetric_augment: true
optim:
  lr: 2.0e-4
  weight_decay: 1.0e-4
  grad_clip: 1.0
schedule:
  name: onecycle
  max_steps: 5000
  pct_start: 0.05
train:
  seed: 3
  init_weights: default  # the bundled weights
  log_every: 10
  val_every: 500
  save_every: 500
  keep_checkpoints: 2
  time_budget_s: 7000
