# Each entry is instantiated and handed to the Trainer; remove one with ~callbacks.NAME.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.checkpoint_dir}
  filename: "epoch{epoch:03d}-f1{val/f1:.4f}"
  auto_insert_metric_name: false
  monitor: ${optimized_metric}   # the metric that ranks checkpoints (and sweeps: train.yaml)
  mode: max
  save_top_k: 1
  save_last: false      # Lightning 2.6 refreshes last.ckpt only when the best one changes: see below
last_checkpoint:        # every epoch, so that a resumed run (auto_resume, ckpt=) redoes at most one epoch
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.checkpoint_dir}
  filename: last
  monitor: null
  save_top_k: 1
  every_n_epochs: 1
  enable_version_counter: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
