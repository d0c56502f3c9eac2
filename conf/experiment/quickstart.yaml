# @package _global_
# python -m coffee.train +experiment=quickstart
# The README's main command: on CPU, generates a small dataset when it is missing (64 training and 16
# validation pairs at 256 px, the reference model's scale), fine-tunes the model shipped in the package on it
# for one epoch, then prints the validation metrics and, measured by the evaluation on the same validation
# pairs, COFFEE (as `Coffee.relative_pose` runs it) beside the shipped model it started from ("start") and
# OpenCV SIFT. About two minutes on 2 cores.
defaults:
  - override /trainer: cpu
  - override /logger: csv

ckpt: reference                # the shipped weights (architecture, match rule, working scale) ...
ckpt_weights_only: true        # ... as the start of a new run
compare_with: [sift]

data:
  root: data/quickstart        # relative to the working directory; generated on first use
  image_size: 256
  batch_size: 4
  num_workers: 0
  num_pairs:
    train: 64
    val: 16
  generate_if_missing: true
  generate_workers: 2
  generate_options:            # the reference data's settings (a different seed: pairs it never saw)
    subdivisions: 6
    spp: 4
    progress: true
  seed: 1

model:                         # how to fine-tune; the architecture comes from the weights
  loss: lightglue              # the shipped model's own (+experiment=shipped)
  train_at_working_scale: true # on the frames inference sees, resampled to the weights' working scale
  optimizer:
    _target_: torch.optim.AdamW
    lr: 3.0e-5                 # the shipped model's last stage's rate
  scheduler: null              # a constant learning rate
  min_gt_matches: 16

optimized_metric: val/precision@100
callbacks:
  model_checkpoint:
    filename: "epoch{epoch:03d}-p100{val/precision@100:.4f}"

trainer:
  max_epochs: 1
  log_every_n_steps: 4
