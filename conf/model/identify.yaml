# Stage 1b (which part a box holds): a torchvision ResNet18 (no pretrained weights) on a square crop of each box at
# the image's own resolution, with a "no part" class for the detector's false boxes (kspecpose.lit.IdentityModule).
_target_: kspecpose.lit.IdentityModule
net: null              # built from the data's objects and the settings below
crop_size: 64          # the crop's side after resizing; the box's longer side times pad is cropped
pad: 1.2
arch: resnet18         # any torchvision classifier builder (resnet18, resnet34, mobilenet_v3_small, ...)
# Training boxes are the GT boxes jittered as a detector's are (centre shift std as a fraction of the size, log-scale
# std), plus background boxes labelled "no part".
jitter_shift: 0.06
jitter_scale: 0.12
negatives_per_image: 1
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 2.0e-3
  weight_decay: 1.0e-4
scheduler: null        # the learning rate anneals over the budget (callbacks.budget_lr)
scheduler_interval: step
