# @package _global_
model:
  net:
    backbone: resnet18
  n_metric_points: 300
  optimizer:
    lr: 2.0e-3
trainer:
  max_epochs: 5
