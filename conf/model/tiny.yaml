# A model that trains in seconds on a CPU (tests, smoke runs): 128 keypoints, a narrow 64-d descriptor and
# a one-layer 64-d matcher.
defaults:
  - coffee
  - _self_

detector:
  max_keypoints: 128
descriptor:
  descriptor_dim: 64
  stem_width: 8
  block_widths: [8, 16, 32, 64]
  decoder_widths: [32, 32, 32]
matcher:
  descriptor_dim: 64
  n_layers: 1
  num_heads: 4
