# @package _global_
# python -m coffee.train +experiment=finetune data.root=DIR [ckpt=PATH] [key=value ...]
# Fine-tune a trained model on your own pairs: DIR holds a train and a val split in coffee.data's pair
# format (python -m coffee.data.generate renders them), read whole. The network comes from `ckpt`: its
# architecture, match rule, working scale and weights; by default the shipped model, or `fast`, a weights
# file or a Lightning checkpoint. The optimiser starts afresh. The training is the shipped model's last
# stage's: LightGlue's loss on frames resampled to the weights' working scale (as inference resamples
# them), AdamW warmed up over 80 steps to 3e-5, then a cosine to 2e-6 at trainer.max_steps.
# Options:
#   model.pose_loss_weight=1.0   pose-aware: the pose loss through kornia's differentiable five-point
#                                solver on the 256 best matches joins the matching loss
#   model.train_detector=true    the detector's settings train too (the shipped match refiner then no
#                                longer fits the keypoints)
#   trainer=cpu_ddp              two processes of data.batch_size pairs each
defaults:
  - /schedule/warmup_cosine_steps
  - override /trainer: cpu
  - override /logger: csv
  - _self_

ckpt: reference                # the shipped weights (any weights file or checkpoint: ckpt=PATH) ...
ckpt_weights_only: true        # ... as the start of a new run
validate_first: true           # the start's validation at step 0: where the curve begins

data:
  root: ???                    # required: your pairs
  batch_size: 2
  generate_if_missing: false   # your renders: a missing split is an error that names the command

model:                         # how to fine-tune; the architecture comes from the weights
  loss: lightglue
  train_at_working_scale: true
  optimizer:
    _target_: torch.optim.AdamW
    lr: 3.0e-5
  scheduler:
    warmup_steps: 80
    T_max: ${trainer.max_steps}
  pose_loss_kwargs:
    top_k: 256                 # matches the pose term reads, when model.pose_loss_weight > 0
  min_gt_matches: 16           # 65 at 1024 px; a 256 px frame with 512 keypoints holds fewer

optimized_metric: val/precision@100
callbacks:
  lr_monitor:
    logging_interval: step
  model_checkpoint:
    filename: "step{step:05d}-p100{val/precision@100:.4f}"

trainer:
  max_epochs: -1               # the schedule's end ends the run
  max_steps: 1600
