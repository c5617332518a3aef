# DistributedDataParallel, one process per device, for SLURM (hydra/launcher=slurm starts trainer.devices tasks
# per node and Lightning reads the ranks from SLURM) or torchrun (`torchrun --nproc-per-node 4 train.py trainer=ddp
# trainer.devices=4`). Not for a local Hydra multirun: use ddp_spawn there (see ddp_spawn.yaml).
# The global batch is devices x num_nodes x data.batch_size (the paper: 32 in all).
defaults:
  - default
strategy: ddp
accelerator: gpu
devices: 2  # per node; torchrun/SLURM must start this many processes per node
num_nodes: 1
sync_batchnorm: false  # the models use LayerNorm/RMSNorm only
precision: bf16-mixed
use_distributed_sampler: true  # shards each epoch's sampled indices (the datamodules' weighted samplers) over ranks
