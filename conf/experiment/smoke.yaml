# @package _global_
# A seconds-long run for tests: a handful of 128 px pairs, a narrow descriptor, a one-layer 64-d matcher,
# one epoch.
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
  generate_options:
    subdivisions: 4
    spp: 2
    pairs_per_shape: 2
    progress: false

model:
  detector:
    max_keypoints: 128
  descriptor:
    descriptor_dim: 64
    stem_width: 8
    block_widths: [8, 16, 32, 64]
    decoder_widths: [32, 32, 32]
  matcher:
    descriptor_dim: 64
    input_dim: 64
    n_layers: 1
    num_heads: 4
  optimizer: adamw
  lr: 1.0e-3
  min_gt_matches: 1

trainer:
  max_epochs: 1
  log_every_n_steps: 1
  enable_model_summary: false
