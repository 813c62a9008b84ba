# The default callbacks plus a kept checkpoint every `timed_checkpoint.train_time_interval.minutes` of wall-clock
# training, for accuracy-against-training-time studies (scripts/refine_convergence.py): `callbacks=timed`.
defaults:
  - default
timed_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints/timed
  filename: "step_{step:06d}"
  auto_insert_metric_name: false
  monitor: null
  save_top_k: -1
  save_last: false
  train_time_interval:
    _target_: datetime.timedelta
    minutes: 5
