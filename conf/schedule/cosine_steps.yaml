# @package model
# A cosine from the optimiser's learning rate to eta_min over T_max optimiser steps (stepped every step).
# torch's CosineAnnealingLR rises again after T_max: set trainer.max_steps to it. In an experiment's
# defaults: `- /schedule/cosine_steps` (after the experiment it extends), then set T_max there.
defaults:
  - none
  - _self_

scheduler:
  _target_: torch.optim.lr_scheduler.CosineAnnealingLR
  _partial_: true
  T_max: 1600
  eta_min: 2.0e-6
scheduler_interval: step
