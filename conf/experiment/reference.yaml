# @package _global_
# python -m coffee.train +experiment=reference
# A reference model from scratch on 2 CPU cores in under two hours (the first stage of the shipped model
# ran it with the overrides in +experiment=shipped's header): 3840 training and 32 validation pairs at 256 px (generated under data/reference on
# first use, with fixed seeds, so the run is reproducible end to end), 512 keypoints, the paper's 17-layer
# descriptor at half width (128-d) and a 5-layer 128-d LightGlue. Everything else is the paper's recipe but
# the learning rate (AdamW at 1e-3 with the paper's 0.95 decay per 160 steps: two hours, not days).
# For speed: two DDP processes of 4 pairs (8 a step), pairs in memory, the frozen detector's output cached,
# and training steps at the detector's best 128 keypoints (validation keeps 512).
defaults:
  - override /trainer: cpu_ddp
  - override /logger: csv
  - override /model: reference

data:
  root: data/reference
  image_size: 256
  batch_size: 4               # per process: 8 pairs a step over trainer.devices=2
  num_workers: 0
  in_memory: true
  num_pairs:
    train: 3840
    val: 32
  generate_if_missing: true
  generate_workers: 2
  generate_options:
    subdivisions: 6
    spp: 4
    progress: true

model:
  optimizer:
    _target_: torch.optim.AdamW
    lr: 1.0e-3
  scheduler:
    gamma: 0.857               # 0.95 per 160 steps (0.95^3 an epoch of 480 steps)
  min_gt_matches: 16           # 65 at 1024 px; a 256 px frame with 512 keypoints holds fewer
  train_max_keypoints: 128     # training steps only (validation keeps 512): 2.9x the steps a minute

# F1 at the matcher's 0.1 threshold stays 0 for the first epochs: rank checkpoints (and sweeps) by P@100.
optimized_metric: val/precision@100
callbacks:
  model_checkpoint:
    filename: "epoch{epoch:03d}-p100{val/precision@100:.4f}"

trainer:
  max_epochs: 30
  max_time: "00:01:45:00"      # stop cleanly within two hours (the last checkpoint is kept)
  log_every_n_steps: 10
