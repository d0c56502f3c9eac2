# @package _global_
# python -m coffee.train +experiment=lightglue_continue ckpt=start.pt
# How the shipped coffee/weights/coffee-reference.pt was trained from the one shipped before it (the 799-step
# +experiment=lightglue model: `git show 83e9bf2:coffee/weights/coffee-reference.pt > start.pt`): twice the
# training pairs and a cosine decay over optimiser steps, on the reference's two DDP processes of 2 pairs.
# With ckpt=coffee/weights/coffee-reference.pt it continues from the shipped model. docs/training.md has the
# learning curve (the shipped run was stopped by hand after its step-1440 validation).
defaults:
  - /experiment/lightglue
  - /schedule/cosine_steps
  - _self_

data:
  num_pairs:
    train: 2560                # the first 1280 are the reference's: the generator plans each pair on its own
model:                         # AdamW at 1e-4 and LightGlue's loss come from lightglue
  scheduler:
    T_max: 1600                # optimiser steps: 2.5 epochs of 640
callbacks:
  lr_monitor:
    logging_interval: step
  model_checkpoint:
    filename: "step{step:05d}-p100{val/precision@100:.4f}"
trainer:
  val_check_interval: 0.25     # every 160 steps, about 11 minutes on 2 cores
  max_steps: 1600              # = T_max
  max_time: "00:01:55:00"
