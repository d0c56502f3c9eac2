# python -m coffee.data.generate root=DIR split=train num_pairs=N image_size=S seed=K [workers=W]
# Fan out over machines: shard=i num_shards=n renders every n-th task; all shards write the same manifest.
#   python -m coffee.data.generate -m root=DIR split=train num_pairs=10000 num_shards=8 'shard=range(0,8)'
# (add hydra/launcher=joblib or hydra/launcher=submitit_slurm when those plugins are installed).
defaults:
  - generate_options@options   # coffee.data.options.GenerateOptions: every option, its default and type
  - _self_

root: data/asteroids
split: train          # train | val | test (random relative rotations) | benchmark (tumbling Apophis)
                      # | bias (a low-relief body in a steady spin under a fixed sun)
                      # | spin (a whole turn) | tumble (torque-free, uniform time steps, any length)
num_pairs: 64
image_size: 256
seed: 0               # with the split name, fixes every shape, pose, sun and noise sample
workers: 1            # render processes on this machine
shard: 0
num_shards: 1

# The options of GenerateOptions (`--cfg job` lists them all), e.g. options.spp=4 options.subdivisions=5.
options:
  shard: ${shard}
  num_shards: ${num_shards}

hydra:
  output_subdir: null
  job:
    chdir: false
  run:
    dir: ${root}/logs/${split}
  sweep:
    dir: ${root}/logs/multirun
    subdir: ${split}_shard${shard}
