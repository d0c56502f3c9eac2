# @package _global_
# python -m coffee.lit.export START.pt start.pt --nms-radius 2
# python -m coffee.train +experiment=lightglue_working_scale_continue ckpt=start.pt
# The fifth stage: lightglue_working_scale again, from its own result (START.pt, whose curve was still
# rising at its last validation: git show 65ae47c:coffee/weights/coffee-reference.pt), its keypoints
# spaced 2 px apart in the 2x working frame (1 px of the renders, the ground truth's threshold: at 1 px
# spacing a keypoint's neighbour also lies within it, and the ground truth calls it unmatched), a gentler
# start: every continued run before fell 4-6 points while a fresh AdamW took full-rate steps, so here a
# linear warm-up over 80 steps to half the rate (5e-5), then a cosine to 2e-6 over 960 steps. Validates
# the start first (its step-0 point).
defaults:
  - /experiment/lightglue_working_scale
  - /schedule/warmup_cosine_steps
  - _self_

validate_first: true
model:
  optimizer:
    lr: 5.0e-5
  scheduler:
    warmup_steps: 80
    T_max: 960                 # optimiser steps: 1.5 epochs of 640, the last validation at step 959
trainer:
  max_steps: 960               # = T_max
  max_time: "00:01:50:00"
