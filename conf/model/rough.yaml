# Rough stage (paper §III-C): ResNet34 viewpoint (64) / in-plane (60) classifier + 2D centre offset,
# loss CE + CE + MSE. Crop size, bins and crop pad follow the data config, so set them there
# (data.crop_size=..., data.rough_crop_pad=...); the fallbacks apply to data configs without those keys.
_target_: kspecpose.lit.RoughPoseModule
n_viewpoints: ${oc.select:data.n_viewpoints,64}
n_inplane: ${oc.select:data.n_inplane,60}
crop_size: ${oc.select:data.crop_size,240}
# The square crop box is square_box(object box, crop_pad): the depth decoding divides by it.
crop_pad: ${oc.select:data.rough_crop_pad,1.2}

net:
  _target_: kspecpose.models.RoughPoseNet
  backbone: resnet34        # resnet18 | resnet34 | resnet50
  weights: null             # or a local state-dict file (torchvision ResNet or RoughPoseNet); nothing is downloaded
  n_viewpoints: ${..n_viewpoints}
  n_inplane: ${..n_inplane}
  crop_size: ${..crop_size}
  hidden: 0                 # 0: heads directly on the pooled feature, as in the paper
  dropout: 0.0

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-3
  weight_decay: 1.0e-4

scheduler:
  _target_: torch.optim.lr_scheduler.CosineAnnealingLR
  _partial_: true
  T_max: ${trainer.max_epochs}
scheduler_interval: epoch

# Loss: L_vp + L_ipr + L_2Doff with weights (w_vp, w_ipr, w_off); optional smoothing toward neighbouring bins
# (n_vp_neighbours nearest Fibonacci viewpoints, ipr_radius in-plane bins each side) and class weights.
loss_weights: [1.0, 1.0, 1.0]
smoothing: 0.0
n_vp_neighbours: 6
ipr_radius: 1
vp_class_weights: null
ipr_class_weights: null

# Classify the allocentric rotation (what the crop shows) instead of the camera-frame one (the paper's,
# RoughBatch.vp/ipr): a crop does not show where in the image it was cut from.
allocentric: true

# Decoding and metrics.
decode_mode: argmax         # argmax | topk_blend
decode_k: 4
refine_depth: true
n_metric_points: 500
sym_step_deg: 1.0
add_threshold: 0.1
add_s_threshold: 0.01
