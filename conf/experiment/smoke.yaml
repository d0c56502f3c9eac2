# @package _global_
# A seconds-long run for tests: a handful of 128 px pairs, a one-layer 64-d matcher, one epoch.
# Point data.root at a scratch directory.
defaults:
  - override /trainer: cpu
  - override /logger: csv

data:
  root: data/smoke
  image_size: 128
  batch_size: 2
  num_workers: 0
  num_pairs:
    train: 4
    val: 2
  generate_if_missing: true

model:
  detector:
    max_keypoints: 128
  descriptor: {}
  matcher:
    descriptor_dim: 256
    n_layers: 1
    num_heads: 4
  optimizer: adamw
  lr: 1.0e-3
  min_gt_matches: 1

trainer:
  max_epochs: 1
  log_every_n_steps: 1
  enable_model_summary: false
