# @package _global_
# Refinement phase 1 only: flow + segmentation, stopping once val/mask_iou reaches the gate.
# Continue with `stage=refine model.init_checkpoint=runs/refine_pretrain/checkpoints/last.ckpt`.
defaults:
  - override /model: refine
stage_name: refine_pretrain
monitor: val/mask_iou
monitor_mode: max
model:
  phase: 1
callbacks:
  iou_gate:
    _target_: kspecpose.lit.IoUGateCallback
    threshold: ${model.gate_threshold}
    monitor: val/mask_iou
    switch: false
    stop_when_reached: true
