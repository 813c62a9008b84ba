# @package _global_
model:
  net:
    width: 0.25
    pose_hidden: 128
  optimizer:
    lr: 1.0e-3
  n_iter_train: 2
  n_iter_test: 4
  n_metric_points: 300
  gate_threshold: 0.85      # the paper's gate
loss:
  n_points: 500
trainer:
  max_epochs: 5
data:
  # Four starts of every training instance computed once and held in memory (about 140 kB each at 96 px): the
  # network's step, not the loader, then sets the pace (docs/accuracy.md, "Why the mask IoU stops").
  precompute_variants: 4
