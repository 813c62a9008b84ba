# @package _global_
# Stage 1c of the cascade: the box refiner that reads each detector box again at the image's own resolution
# (`python train.py stage=box_refine`). It trains on the detector's data (composited images; the source's own images for
# validation) and is written as checkpoint_dir/box_refine.ckpt, which PoseEstimator.from_checkpoint_dir and
# `kspecpose evaluate` pick up beside detect.ckpt (docs/accuracy.md, detector section, session 38).
defaults:
  - override /model: box_refine

stage_name: box_refine
data:
  detect_images: composite
  detect_class_agnostic: false  # the labels only name the per-part errors it logs
  batch_size: 8
trainer:
  max_epochs: 2
callbacks:
  budget_lr:
    _target_: kspecpose.lit.BudgetLR
monitor: val/side_err
monitor_mode: min
