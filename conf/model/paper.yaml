# The paper's model as the authors ran it at 1024 px: coffee.yaml with 4096 keypoints.
defaults:
  - coffee
  - _self_

detector:
  max_keypoints: 4096
