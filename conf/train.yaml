# python -m coffee.train [experiment=NAME] [key=value ...]
# Groups: data (the dataset engine's pairs), model (CoffeeModule), trainer (Lightning), logger, callbacks.
# Experiments under experiment/ override them all (`# @package _global_`); pick one with experiment=NAME
# (coffee.train also takes the spelling +experiment=NAME).
defaults:
  - _self_
  - data: asteroids
  - model: coffee
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - experiment: null  # last, so that an experiment overrides the groups above

seed: 0             # seeds python, numpy and torch (and dataloader workers)
ckpt: null          # a checkpoint: resumes training from it (weights, optimiser, epoch)
ckpt_weights_only: false  # true: take only the network from `ckpt` (also a weights file, or `reference`:
                          # the shipped model) and start a new run (fine-tuning)
validate_first: false  # true: validate the start before a new (not resumed) run trains, logged at step 0
auto_resume: true   # resume from <output_dir>/checkpoints/last.ckpt when it exists and ckpt is null
compare_with: []    # after training, evaluate the model beside these methods (e.g. [sift]) on the val pairs
optimized_metric: val/f1  # what `main` returns to a sweeper (e.g. Optuna) and what ranks the checkpoints

paths:
  output_dir: ${hydra:runtime.output_dir}   # fix it with hydra.run.dir=DIR to make a run resumable
  checkpoint_dir: ${paths.output_dir}/checkpoints

hydra:
  job:
    chdir: false
  job_logging:
    root:
      handlers: [file]   # <output_dir>/train.log; Lightning prints to the console itself (no duplicates)
