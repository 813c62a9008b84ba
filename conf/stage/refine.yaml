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
