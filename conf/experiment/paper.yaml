# @package _global_
# The paper's recipe ("Training"): Adam, learning rate 1e-5, exponential decay 0.95 per epoch, 50 epochs,
# the full model (17-layer sparse ResNet, LightGlue 256-d x 9 layers x 4 heads), 1 px ground truth.
# The authors rendered 1024x1024 8-bit frames at f = 1024 px and kept 4096 keypoints; the dataset size is
# not given in the paper. Meant for a GPU: python -m coffee.train +experiment=paper trainer=gpu
# (or trainer=ddp, see docs/training.md).
defaults:
  - override /trainer: gpu
  - override /logger: tensorboard

data:
  image_size: 1024
  batch_size: 4

model:
  detector:
    max_keypoints: 4096
  descriptor: {}
  matcher:
    descriptor_dim: 256
    n_layers: 9
    num_heads: 4
  loss: paper
  optimizer: adam
  lr: 1.0e-5
  lr_gamma: 0.95
  gt_threshold: 1.0
  min_gt_matches: 65           # the authors skip pairs with 64 ground-truth matches or fewer

trainer:
  max_epochs: 50
