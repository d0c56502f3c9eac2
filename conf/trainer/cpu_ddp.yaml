# Data parallel over the cores of one CPU machine (DDP over gloo, one process and one thread per core):
# `python -m coffee.train trainer=cpu_ddp trainer.devices=2`. The batch size in data/ is per process.
defaults:
  - cpu
strategy: ddp
devices: 2
# Per-process batch statistics (as in trainer/ddp.yaml: SyncBatchNorm cannot take a SparseTensor).
sync_batchnorm: false
use_distributed_sampler: true
