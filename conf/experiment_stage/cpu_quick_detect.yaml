# @package _global_
data:
  batch_size: 4
trainer:
  max_epochs: 6
