# @package _global_
# python -m coffee.train +experiment=quickstart
# The README's main command: on CPU, generates a small dataset when it is missing (64 training and 16
# validation pairs at 128 px), trains a reduced COFFEE (3-layer 128-d matcher, narrow descriptor) for a
# few minutes on 2 cores, then prints the validation metrics and where the best checkpoint is.
defaults:
  - override /trainer: cpu
  - override /logger: csv

data:
  root: data/quickstart        # relative to the working directory; generated on first use
  image_size: 128
  batch_size: 4
  num_workers: 0
  num_pairs:
    train: 64
    val: 16
  generate_if_missing: true
  generate_options:            # coarser meshes and fewer samples than the default: seconds per pair
    subdivisions: 5
    spp: 4
    pairs_per_shape: 2
    progress: true

model:
  detector:
    max_keypoints: 256
  descriptor:                  # the paper's 17-layer layout at half width, 128-d out
    descriptor_dim: 128
    stem_width: 8
    block_widths: [16, 32, 64, 128]
    decoder_widths: [64, 64, 64]
  matcher:
    descriptor_dim: 128
    input_dim: 128
    n_layers: 3
    num_heads: 4
  optimizer: adamw
  lr: 1.0e-3                   # far above the paper's 1e-5: minutes, not days
  lr_gamma: 0.95
  min_gt_matches: 8            # 65 at 1024 px; a 128 px frame holds far fewer keypoints

callbacks:
  model_checkpoint:            # F1 at the matcher's 0.1 threshold stays 0 for the first epochs: rank by P@100
    monitor: val/precision@100
    filename: "epoch{epoch:03d}-p100{val/precision@100:.4f}"

trainer:
  max_epochs: 8
  log_every_n_steps: 4
