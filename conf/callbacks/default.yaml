model_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  auto_insert_metric_name: false
  save_last: false
  save_top_k: 1
  monitor: ${monitor}
  mode: ${monitor_mode}
# last.ckpt after every epoch, for ckpt_path=last: Lightning's monitored checkpoint rewrites last.ckpt only when the
# monitor improves, so a flat metric (val/add_0.1d through the refiner's phase 1) would resume from an old epoch.
latest_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: latest
  monitor: null
  save_top_k: 1
  save_last: true
  every_n_epochs: 1
  # Overwrite last.ckpt even when an older run left one there, instead of writing last-v1.ckpt beside it.
  enable_version_counter: false
lr_monitor:
  _target_: pytorch_lightning.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:
  _target_: pytorch_lightning.callbacks.TQDMProgressBar
  refresh_rate: 1
