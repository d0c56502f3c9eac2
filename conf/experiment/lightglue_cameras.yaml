# @package _global_
# python -m coffee.train +experiment=lightglue_cameras ckpt=coffee/weights/coffee-reference.pt
# The seventh stage: the shipped model (the sixth) trained further on frames of a second camera beside the
# reference's. Every stage before saw one camera only (256 px, 53 degrees, 8 bit), resampled up 2x to the
# working frame, while users' cameras are sharper, narrower and 12-16 bit, resampled down to it. The second
# set is 1024 pairs through 512 px at a 30 degree field of view, 16 bit, the body filling 0.35-0.9 of the
# frame (new shapes, seed 21), so that the working frame meets both up- and down-sampled frames:
#   python -m coffee.data.generate root=data/cam512 split=train num_pairs=1024 image_size=512 seed=21 \
#       workers=2 options.spp=4 options.subdivisions=6 options.fov_deg=30 options.bit_depth=16 \
#       'options.fill=[0.35,0.9]'
# The two sets are read as one (data.extra_train; each batch holds one frame size). The rest is the sixth
# stage's: LightGlue's loss, AdamW warmed up over 80 steps to 3e-5, a cosine to 2e-6, two DDP processes of
# 2 pairs, every checkpoint kept for the choice across cameras (coffee.eval.calibrate match-rule --also).
# Measured, not shipped (docs/training.md, "Two cameras at once"): the training signal rose, and pair by
# pair the added camera's poses got closer and an unseen camera's farther.
defaults:
  - /experiment/lightglue_working_scale_continue
  - _self_

data:
  extra_train: [data/cam512]
model:
  optimizer:
    lr: 3.0e-5
  scheduler:
    warmup_steps: 80
    T_max: 1120                # optimiser steps: 1.25 epochs of 896 (3584 pairs in steps of 4)
callbacks:
  model_checkpoint:
    save_top_k: -1             # every validation's checkpoint: the choice is made across cameras
trainer:
  val_check_interval: 160      # training steps between validations, about 12 minutes on 2 cores
  max_steps: 1120              # = T_max
  max_time: "00:01:30:00"
