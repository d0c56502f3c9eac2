# @package _global_
# The paper's recipe ("Training"): Adam, learning rate 1e-5, exponential decay 0.95 per epoch, 50 epochs,
# the full model (17-layer sparse ResNet, LightGlue 256-d x 9 layers x 4 heads), 1 px ground truth.
# The authors rendered 1024x1024 8-bit frames at f = 1024 px and kept 4096 keypoints; the dataset size is
# not given in the paper. The descriptor convolves over the selected keypoints, as the authors' code does;
# +model.descriptor.support=edges convolves over every lit-to-dark edge site, the paper's wording.
# Meant for a GPU: python -m coffee.train +experiment=paper trainer=gpu (or trainer=ddp).
defaults:
  - override /trainer: gpu
  - override /logger: tensorboard
  - override /model: paper

data:
  image_size: 1024
  batch_size: 4

model:                         # the paper's recipe, stated here whatever model/coffee.yaml defaults to
  loss: paper
  optimizer:
    _target_: torch.optim.Adam
    lr: 1.0e-5
  scheduler:
    gamma: 0.95
  gt_threshold: 1.0
  min_gt_matches: 65           # the authors skip pairs with 64 ground-truth matches or fewer

trainer:
  max_epochs: 50
