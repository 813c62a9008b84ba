# @package _global_
# Stage 1 of the cascade: 2D detection of the parts in the full image (`python train.py stage=detect`).
defaults:
  - override /model: detect

stage_name: detect
# COCO mAP at IoU 0.5: the crops downstream are padded around the box, so a loose box is good enough.
monitor: val/map_50
monitor_mode: max
