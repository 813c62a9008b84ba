# `trainer=ddp trainer.devices=N trainer.num_nodes=M`; on CPU-only machines Lightning uses the gloo backend.
defaults:
  - default
accelerator: auto
strategy: ddp
devices: 2
num_nodes: 1
sync_batchnorm: true
use_distributed_sampler: true
