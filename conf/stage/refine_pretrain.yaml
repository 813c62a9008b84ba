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
  # Lightning writes last.ckpt only when the monitored metric improves; val/add_0.1d is flat through phase 1,
  # so without this ckpt_path=last (and model.init_checkpoint=.../last.ckpt) would get epoch 0.
  latest_checkpoint:
    _target_: pytorch_lightning.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: latest
    monitor: null
    save_top_k: 1
    save_last: true
    every_n_epochs: 1
