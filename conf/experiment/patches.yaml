# @package _global_
# Beyond the paper: fine-tune a shadow-size reference to also read an oriented 5x5 image patch (2 px
# spacing, turned to the light's direction) beside each shadow size. First grow the weights, whose new
# patch inputs start at zero (the same descriptors until training moves them), then fine-tune:
#   python -m coffee.lit.export REFERENCE.ckpt grown.pt --working-scale reference --add-patches 5 2.0
#   python -m coffee.train +experiment=patches ckpt=grown.pt
# (REFERENCE.ckpt: coffee/weights/coffee-reference-v1.ckpt). docs/training.md gives what four epochs of it did.
defaults:
  - /experiment/reference

data:
  batch_size: 2                # 4 pairs a step at every keypoint, as its measured run was trained
  num_pairs:
    train: 1280                # (the reference recipe now: 3840)

ckpt_weights_only: true        # the grown weights' architecture; the optimiser starts afresh
model:
  train_max_keypoints: null    # (the reference recipe now: 8 pairs at 128 keypoints)
  scheduler:
    gamma: 0.95                # per epoch of 1280 pairs (the reference recipe now: 0.857 per epoch of 3840)
  optimizer:
    lr: 3.0e-4                 # the reference's schedule had decayed to 3.6e-4 when it stopped
trainer:
  max_time: "00:01:15:00"
