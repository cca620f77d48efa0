# Paper pre-training recipe (data-and-protocols.md §3): SceneFlow cleanpass, 35,454 training pairs.
# AdamW (0.9/0.999, wd 1e-4), OneCycle max lr 2e-4 (PyTorch defaults otherwise), 40 epochs,
# global batch 14, random crops 256x512, D_max 192, loss weights 0.5/0.5/0.7/1.0, mixed precision on GPU.
#   torchrun --nproc_per_node 2 -m stereomamba train configs/sceneflow.yaml --set data.root=/data/sceneflow
model_name: stereomamba
model:
  max_disp: 192
data:
  dataset: sceneflow
  root: ""            # set with --set data.root=DIR
  train_split: train
  val_split: test
  crop_size: [256, 512]
  batch_size: 14      # global batch (split over the processes)
  val_batch_size: 1
  num_workers: 4
  color_augment: false
  val_max_pairs: 500  # a fixed subset keeps validation short; evaluate the full test set with `stereomamba evaluate`
optim:
  name: adamw
  lr: 2.0e-4
  betas: [0.9, 0.999]
  weight_decay: 1.0e-4
  grad_clip: 0.0
schedule:
  name: onecycle
  epochs: 40
  pct_start: 0.3
loss:
  weights: [0.5, 0.5, 0.7, 1.0]
train:
  seed: 0
  amp: bf16
  log_every: 50
  val_every: 5000
  save_every: 2500
  keep_checkpoints: 3
