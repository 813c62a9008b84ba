# `trainer=ddp trainer.devices=N trainer.num_nodes=M`; on CPU-only machines Lightning uses the gloo backend.
defaults:
  - default
accelerator: auto
strategy: ddp
devices: 2
num_nodes: 1
# SyncBatchNorm is GPU-only in torch: add trainer.sync_batchnorm=true on GPU nodes.
sync_batchnorm: false
use_distributed_sampler: true
