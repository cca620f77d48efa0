# Paper fine-tuning on SCARED (authors' code: OneCycle with max lr 1e-3), from the SceneFlow weights:
# 150 epochs, global batch 5, random crops 384x640, on the 25 training pairs (frame 000000 of each
# keyframe of datasets 1, 2, 3, 6, 7). init_weights is loaded strictly (our checkpoint folder or the
# output of `stereomamba convert`); point it at yours:
#   stereomamba train configs/scared-finetune-onecycle.yaml --set data.root=/data/scared --set train.init_weights=weights/sceneflow
model_name: stereomamba
model:
  max_disp: 192
data:
  dataset: scared
  root: ""
  train_split: train
  val_split: test  # as the authors' code: best is then chosen on the test frames (docs/training.md)
  crop_size: [384, 640]
  batch_size: 5
  val_batch_size: 1
  num_workers: 2
  color_augment: false
  val_max_pairs: 100
optim:
  name: adamw
  lr: 1.0e-3
  betas: [0.9, 0.999]
  weight_decay: 1.0e-4
schedule:
  name: onecycle
  epochs: 150
  pct_start: 0.3
loss:
  weights: [0.5, 0.5, 0.7, 1.0]
train:
  seed: 0
  amp: bf16
  init_weights: weights/sceneflow
  log_every: 5
  val_every: 50
  save_every: 50
  keep_checkpoints: 3
