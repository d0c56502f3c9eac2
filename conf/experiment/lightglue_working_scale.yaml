# @package _global_
# python -m coffee.train +experiment=lightglue_working_scale ckpt=start.pt
# Fine-tune on the frames inference sees: the model runs every frame resampled to its working scale, 2x
# finer than the 256 px training renders, where the one shipped before this run matched far worse than on
# the renders as they are (coffee.evaluate, val: 31 % P@100 at 2x against 48 % at 1x). The fourth stage
# (git show 65ae47c:coffee/weights/coffee-reference.pt) is this run from that one (git show 9a74f88:...);
# the shipped model continues it (lightglue_working_scale_continue). Training and validation resample
# the same way (model.train_at_working_scale; the start's weights carry the scale). The rest is
# lightglue_continue's: its pairs, AdamW at 1e-4, a cosine per step, two DDP processes of 2 pairs; about
# 5 s a step on 2 cores (the frames have twice the keypoints). docs/training.md has the learning curve.
defaults:
  - /experiment/lightglue_continue
  - _self_

model:
  train_at_working_scale: true
  scheduler:
    T_max: 1100                # optimiser steps: 1.7 epochs of 640
trainer:
  max_steps: 1100              # = T_max
  max_time: "00:01:45:00"
