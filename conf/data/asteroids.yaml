# The synthetic asteroid pairs (coffee.data); missing splits are generated in prepare_data.
defaults:
  - /generate_options@generate_options   # GenerateOptions' defaults and types; set below what differs
  - _self_

_target_: coffee.lit.datamodule.AsteroidDataModule
root: data/asteroids
image_size: 256
batch_size: 4
num_workers: 0
num_pairs:
  train: 64
  val: 16
generate_if_missing: true
seed: 0
generate_workers: 1
generate_options:
  subdivisions: 6
  spp: 8
pin_memory: false
in_memory: false        # true: keep train/val pairs in memory once read (1 MB a pair at 256 px)
extra_train: []         # more training sets, "ROOT" or "ROOT:SPLIT" (other cameras); never generated here
