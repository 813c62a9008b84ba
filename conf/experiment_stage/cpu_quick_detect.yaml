# @package _global_
# From-scratch detection is the slowest stage on a CPU. The measured-best recipe for a CPU-hour (docs/accuracy.md,
# "The detector: recipes against CPU-minutes", sessions 7-8): the small anchor-free CenterNet on a stride-4 map, the
# 640x480 image halved (min_size/max_size: set them to half of data.image_size for other image sizes), one shared
# "part" heat map with an identity head (each box's label and its probabilities), trained on composites
# (conf/stage/detect.yaml), with the learning rate falling linearly to zero over the budget (BudgetLR: give the
# budget as trainer.max_time=HH:MM:SS, or keep the epochs). It makes about 6 images per second of one CPU thread,
# against 2 for the mobile Faster R-CNN, and reached mAP@0.5 0.44 after 15 CPU-minutes where that one had 0.06.
# experiment=paper keeps FCOS-ResNet18.
model:
  net:
    arch: centernet_s4
    min_size: 240
    max_size: 320
    identity_head: true
    test_scales: [1.0, 1.5, 2.0]  # inference also at 1.5x and 2x the training resolution, boxes merged by voting: the
                             # small parts (docs/accuracy.md, detector section, sessions 13 and 20: recall 90.5 -> 95.1 %
                             # on a held-out split, about 2x the time of [1.0, 1.5]); [1.0]: one scale, the fastest
    num_classes: null   # the data's largest obj_id + 1 (train() fills it in)
  class_agnostic: false
  scheduler: null
  # A heat-map peak is a calibrated-looking but low score early in training: the cut that the pipeline uses,
  # chosen on the generated calib split (not the test split) by benchmarks/detector_curve.py --sweep.
  score_threshold: 0.3
data:
  batch_size: 8
  detect_class_agnostic: false
trainer:
  max_epochs: 6
callbacks:
  budget_lr:
    _target_: kspecpose.lit.BudgetLR
