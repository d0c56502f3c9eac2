# @package _global_
# python -m coffee.train +experiment=reference
# The first reference model, coffee/weights/coffee-reference-v1.ckpt (the start of the shipped one:
# +experiment=lightglue), trained on one CPU core in under two hours: 1280 training and 32 validation
# pairs at 256 px, 512 keypoints, the paper's 17-layer descriptor at half width (128-d) and a 5-layer
# 128-d LightGlue. Everything else is the paper's recipe but the learning rate (AdamW at 1e-3 with the
# paper's 0.95 decay per epoch: two hours, not days). The data is generated on
# first use with the same seeds, so the run is reproducible end to end.
# The speed-ups (python -m coffee.bench train): two processes of 4 pairs (8 pairs a step; the first
# reference run took 4 in one process), pairs in memory, the frozen detector's output cached, and training
# steps at the detector's best 128 keypoints (validation keeps 512): 3.2x the pairs per core-minute of
# 512 keypoints at 4 pairs a step, and as much learned per pair (docs/training.md, "The keypoint budget"
# and "Throughput"). 3840 training pairs: at 1280 the validation stopped improving after about 25 epochs
# while the training loss kept falling; 3840 went past it at the same steps ("As long as it improves").
# +experiment=lightglue and patches pin the recipe their stages were trained with.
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
    train: 3840               # 1280 levelled off after 25 epochs; 2560 more render in 14 min on 2 cores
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
    gamma: 0.857               # 0.95 per 160 steps as at 1280 pairs (0.95^3; 480 steps an epoch)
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
