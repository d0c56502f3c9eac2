# Multi-GPU / multi-node data parallel (docs/training.md). Under SLURM, `srun python -m coffee.train
# trainer=ddp trainer.devices=<gpus per node> trainer.num_nodes=<nodes>`; Lightning reads the ranks from
# SLURM's environment. The batch size in data/ is per process.
defaults:
  - cpu
accelerator: gpu
strategy: ddp
devices: 4
num_nodes: 1
sync_batchnorm: true   # the descriptor's batch norms see every process's sites
use_distributed_sampler: true
