# @package _global_
# One train and one val batch through the full code path; no checkpoints or logs written by Lightning.
trainer:
  fast_dev_run: true
  accelerator: cpu
  devices: 1
data:
  num_workers: 0
