# @package _global_
# Stage 1 of the cascade: 2D detection of the parts in the full image (`python train.py stage=detect`).
defaults:
  - override /model: detect

stage_name: detect
# The measured-best recipe on a CPU (docs/accuracy.md, "The detector: learning curves"): one class-agnostic "part"
# class, trained on composited images (sprites of each part rendered once, pasted on varied backgrounds); the
# pipeline identifies each box by template verification. The per-class detector on the source's own images:
# data.detect_images=render data.detect_class_agnostic=false model.net.num_classes=6 (max obj_id + 1).
data:
  detect_images: composite
  detect_class_agnostic: true
model:
  net:
    num_classes: 2
# COCO mAP at IoU 0.5: the crops downstream are padded around the box, so a loose box is good enough.
monitor: val/map_50
monitor_mode: max
