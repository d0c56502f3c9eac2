# A split made in seconds on a CPU (tests, quickstart): 128 px, coarse meshes, 2 spp.
defaults:
  - /generate_options@generate_options   # GenerateOptions' defaults and types; set below what differs
  - _self_

_target_: coffee.lit.datamodule.AsteroidDataModule
root: data/tiny
image_size: 128
batch_size: 2
num_workers: 0
num_pairs:
  train: 4
  val: 2
generate_if_missing: true
seed: 0
generate_workers: 1
generate_options:
  subdivisions: 4
  spp: 2
  pairs_per_shape: 2
  progress: false
pin_memory: false
in_memory: false
extra_train: []
