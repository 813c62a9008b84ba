# @package _global_
# FCOS-ResNet18 at half resolution: from-scratch detection is the slowest stage on a CPU.
model:
  net:
    min_size: 240
    max_size: 320
data:
  batch_size: 4
trainer:
  max_epochs: 4
