# @package model
# A linear warm-up over warmup_steps optimiser steps to the optimiser's learning rate, then a cosine to
# eta_min at T_max, held after (coffee.lit.schedules.warmup_cosine). In an experiment's defaults:
# `- /schedule/warmup_cosine_steps` (after the experiment it extends), then set T_max there.
defaults:
  - none
  - _self_

scheduler:
  _target_: coffee.lit.schedules.warmup_cosine
  _partial_: true
  warmup_steps: 80
  T_max: 1120
  eta_min: 2.0e-6
scheduler_interval: step
