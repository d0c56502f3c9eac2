# python -m coffee.data.generate root=DIR split=train num_pairs=N image_size=S seed=K [workers=W]
# Fan out over machines: shard=i num_shards=n renders every n-th task; all shards write the same manifest.
#   python -m coffee.data.generate -m root=DIR split=train num_pairs=10000 num_shards=8 'shard=range(0,8)'
# (add hydra/launcher=joblib or hydra/launcher=submitit_slurm when those plugins are installed).
root: data/asteroids
split: train          # train | val | test (random relative rotations) | benchmark (tumbling Apophis)
                      # | bias (a low-relief body in a steady spin under a fixed sun)
num_pairs: 64
image_size: 256
seed: 0               # with the split name, fixes every shape, pose, sun and noise sample
workers: 1            # render processes on this machine
shard: 0
num_shards: 1

options:              # fields of coffee.data.generate.GenerateOptions
  pairs_per_shape: 4      # pairs rendered from each procedural shape
  subdivisions: 6         # icosphere level: 4 = 5k faces (tests), 6 = 82k faces (256-512 px)
  model_path: null        # benchmark shape model (null: the bundled Apophis radar model)
  model_min_faces: 60000  # Loop-subdivide the benchmark model to at least this many faces
  fov_deg: 53.13          # vertical field of view; f = image_size / (2 tan(fov/2)) px (53.13: f = image_size)
  fill: [0.55, 0.85]      # fraction of the image height spanned by the body's bounding sphere
  rotation_deg: [5.0, 30.0]   # relative rotation between the frames of a training pair
  phase_deg: [10.0, 100.0]    # sun phase angle
  step_deg: 12.0          # benchmark: smallest rotation between successive frames; bias: the spin a frame
  spin_period_s: 30.0     # benchmark: initial spin period
  perturbation: 0.05      # benchmark: off-intermediate-axis rate fraction (Dzhanibekov flips)
  chunk: 8                # benchmark, bias: consecutive pairs per worker task
  spp: 8                  # samples per pixel (antialiasing; the sun's shadows are exact)
  albedo: 0.12
  peak: 0.9               # radiance of a surface facing the sun
  noise: true             # shot + read noise, quantised to bit_depth bits
  full_well: 4000.0
  read_noise: 0.004
  bit_depth: 8            # 8 | 16: images stored as uint8 | uint16 (with noise on; float32 without)
  variant: null           # mitsuba variant (null: cuda_ad_rgb > llvm_ad_rgb > scalar_rgb; env COFFEE_MITSUBA_VARIANT)
  threads: null           # render threads per worker (null: cores / workers)
  progress: true

hydra:
  output_subdir: null
  job:
    chdir: false
  run:
    dir: ${root}/logs/${split}
  sweep:
    dir: ${root}/logs/multirun
    subdir: ${split}_shard${shard}
