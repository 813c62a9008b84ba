# @package _global_
# Stage 1b of the cascade: the box classifier that labels the detector's boxes (`python train.py stage=identify`).
# It trains on the detector's data (composited images; the source's own images for validation) and is written as
# checkpoint_dir/identify.ckpt, which PoseEstimator.from_checkpoint_dir and `kspecpose evaluate` pick up beside
# detect.ckpt.
defaults:
  - override /model: identify

stage_name: identify
data:
  detect_images: composite
  detect_class_agnostic: false
  batch_size: 8
trainer:
  max_epochs: 2
callbacks:
  budget_lr:
    _target_: kspecpose.lit.BudgetLR
monitor: val/acc
monitor_mode: max
