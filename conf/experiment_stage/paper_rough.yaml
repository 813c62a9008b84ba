# @package _global_
model:
  net:
    backbone: resnet34
trainer:
  max_epochs: 60
