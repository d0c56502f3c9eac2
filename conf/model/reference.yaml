# The reference architecture (+experiment=reference): 512 keypoints, the paper's 17-layer descriptor at
# half width (128-d), a 5-layer 128-d LightGlue. The shipped model (+experiment=shipped) keeps its detector
# and descriptor and takes a pretrained 9-layer 256-d LightGlue.
defaults:
  - coffee
  - _self_

detector:
  max_keypoints: 512
descriptor:
  descriptor_dim: 128
  stem_width: 8
  block_widths: [16, 32, 64, 128]
  decoder_widths: [64, 64, 64]
matcher:
  descriptor_dim: 128
  n_layers: 5
  num_heads: 4
