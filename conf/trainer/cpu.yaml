_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
max_epochs: 50
max_steps: -1
precision: 32-true          # "bf16-mixed" / "16-mixed" on GPUs
fast_dev_run: false         # true: one training and one validation batch, no checkpoints or logs
limit_train_batches: 1.0
limit_val_batches: 1.0
num_sanity_val_steps: 2
val_check_interval: 1.0
check_val_every_n_epoch: 1
accumulate_grad_batches: 1
gradient_clip_val: null
log_every_n_steps: 10
enable_model_summary: true
deterministic: false
benchmark: null
default_root_dir: ${paths.output_dir}
