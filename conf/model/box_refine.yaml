# Stage 1c (each detected box read again): a torchvision ResNet18 trunk (no pretrained weights) on a square crop
# about the box, a feature pyramid to stride 4 and a soft-argmax per side (kspecpose.lit.BoxRefinerModule).
_target_: kspecpose.lit.BoxRefinerModule
net: null              # built from the settings below
crop_size: 96          # the crop's side after resizing (a multiple of 32)
pad: 1.5               # the crop's side over the box's longer side: room for a box a quarter too small on each side
arch: resnet18
width: 64              # pyramid channels
# Training boxes are the GT visible boxes jittered wider than the detector's errors (3-4 % of the longer side per
# side, docs/accuracy.md session 37): centre shift std as a fraction of the size, log-scale std.
jitter_shift: 0.06
jitter_scale: 0.12
samples_per_box: 2
min_side: 8.0
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-3
  weight_decay: 1.0e-4
scheduler: null        # the learning rate anneals over the budget (callbacks.budget_lr)
scheduler_interval: step
