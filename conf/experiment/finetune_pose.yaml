# @package _global_
# python -m coffee.train +experiment=finetune_pose ckpt=PATH/TO/best.ckpt
# Pose-aware fine-tuning: the network (architecture and weights) comes from `ckpt`; training
# restarts with a fresh optimiser and the pose-aware loss through kornia's differentiable five-point
# solver added to the matching loss. Only the training knobs of `model` below apply (loss, weights,
# optimiser, augmentation...): the architecture keys are the checkpoint's.
ckpt: null                     # required: ckpt=PATH on the command line (an error otherwise)
ckpt_weights_only: true

model:
  pose_loss_weight: 1.0
  train_detector: true         # end to end: detector settings, descriptor and matcher
  pose_loss_kwargs:
    top_k: 256
  optimizer:
    lr: 1.0e-5
  scheduler:
    gamma: 0.95

trainer:
  max_epochs: 5
