# @package _global_
# Refinement, both phases in one run: flow + segmentation until val/mask_iou reaches the gate
# (model.gate_threshold), then pose + auxiliary losses. `python train.py stage=refine loss=cosine`.
defaults:
  - override /model: refine
stage_name: refine
monitor: val/add_0.1d
monitor_mode: max
callbacks:
  iou_gate:
    _target_: kspecpose.lit.IoUGateCallback
    threshold: ${model.gate_threshold}
    monitor: val/mask_iou
    switch: true
    stop_when_reached: false
    # A step budget that also opens the gate (for fixed-budget runs); null waits for the threshold, as the paper.
    max_phase1_steps: null
