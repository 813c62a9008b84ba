# @package _global_
model:
  net:
    width: 0.25
    pose_hidden: 128
  optimizer:
    lr: 5.0e-4
  n_iter_train: 2
  n_iter_test: 4
  n_metric_points: 300
  # The paper gates at 0.85; a few CPU epochs rarely reach it, so cpu_quick opens the pose phase earlier.
  gate_threshold: 0.6
loss:
  n_points: 500
trainer:
  max_epochs: 5
data:
  # Four starts of every training instance computed once and held in memory (about 140 kB each at 96 px): the
  # network's step, not the loader, then sets the pace (docs/accuracy.md, "Why the mask IoU stops").
  precompute_variants: 4
