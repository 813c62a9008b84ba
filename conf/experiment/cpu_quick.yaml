# @package _global_
# A small setting that trains usefully on a 2-core CPU in minutes (the README's main job uses it):
# 96x96 crops, ResNet18 rough net, a quarter-width FlowNetS, a few epochs. Stage-specific parts are in
# conf/experiment_stage/cpu_quick_<stage>.yaml, picked up automatically.
defaults:
  - override /trainer: cpu
trainer:
  log_every_n_steps: 5
data:
  crop_size: 96
  batch_size: 16
  num_workers: 2
  # A whole-image hold-out of about this many samples for validation (on-disk data).
  num_val: 40
