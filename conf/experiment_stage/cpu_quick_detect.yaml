# @package _global_
# From-scratch detection is the slowest stage on a CPU: the mobile Faster R-CNN with a stride-16 level at its own
# 320-px input trains about 4x faster per image than the default FCOS-ResNet18 (benchmarks/detector.py --train),
# at a lower mAP for equal CPU time; experiment=paper keeps FCOS-ResNet18.
model:
  net:
    arch: fasterrcnn_mobilenet_v3_large_320_s16_fpn
    min_size: null
    max_size: null
data:
  batch_size: 4
trainer:
  max_epochs: 6
