# Multi-GPU / multi-node data parallel. Under SLURM, `srun python -m coffee.train
# trainer=ddp trainer.devices=<gpus per node> trainer.num_nodes=<nodes>`; Lightning reads the ranks from
# SLURM's environment. The batch size in data/ is per process.
defaults:
  - cpu
accelerator: gpu
strategy: ddp
devices: 4
num_nodes: 1
# Per-process batch statistics: Lightning's sync_batchnorm swaps every nn.BatchNorm subclass, the
# descriptor's SparseBatchNorm included, for torch's dense SyncBatchNorm, which cannot take a
# SparseTensor (and refuses CPU modules).
sync_batchnorm: false
use_distributed_sampler: true
