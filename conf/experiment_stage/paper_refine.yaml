# @package _global_
model:
  net:
    width: 1.0
  gate_threshold: 0.85
  n_iter_train: 2
  n_iter_test: 4
trainer:
  max_epochs: 80
