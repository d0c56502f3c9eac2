# @package _global_
# A seconds-long run for tests: a handful of 128 px pairs, a narrow descriptor, a one-layer 64-d matcher,
# one epoch.
# Point data.root at a scratch directory.
defaults:
  - override /trainer: cpu
  - override /logger: csv
  - override /data: tiny
  - override /model: tiny

data:
  root: data/smoke

model:
  optimizer:
    _target_: torch.optim.AdamW
    lr: 1.0e-3
  min_gt_matches: 1

trainer:
  max_epochs: 1
  log_every_n_steps: 1
  enable_model_summary: false
