# The refinement stage (paper §III-D, §V): FlowNetS refiner on RGB || rendered edges || rendered mask,
# with pose, flow and mask heads, trained in two phases (see conf/stage/refine.yaml).
_target_: kspecpose.lit.RefinerModule
net:
  _target_: kspecpose.models.RefineNet
  in_channels: 5
  width: 1.0              # FlowNetS widths; e.g. 0.125 for quick CPU runs and tests
  batch_norm: true
  use_flow: true          # Table II ablation: model.net.use_flow=false
  use_mask: true          # Table II ablation: model.net.use_mask=false (then training starts in phase 2)
  rot_repr: axis_angle    # or quaternion
  z_repr: log             # d_z = exp(out); or scale (d_z = 1 + out)
  flow_scale: 1.0         # flow head unit, px (FlowNetS: 20; see RefineNet)
  pose_hidden: 256
  pose_pool: 4
  # skip: the mask at the crop's resolution through skip connections (measured better than FlowNetS's 1/4 decoder
  # level, docs/accuracy.md "Why the mask IoU stopped near 0.45"); quarter: that 1/4 level upsampled
  mask_head: skip
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4
scheduler: null
loss: ${loss}             # the loss group: loss=cosine | loss=l1
n_iter_train: 2           # DeepIM iterations unrolled per phase-2 step (the pose is detached between them)
n_iter_test: 4            # iterations in validation / test (accuracy logged after each)
phase: 1                  # 1: flow + mask only, until the IoU gate opens; 2: pose + aux losses
gate_threshold: 0.85      # val/mask_iou that ends phase 1 (paper: 85 %)
render_backend: torch     # in-loop re-rendering at iterations > 1
edge_width: 1.0           # must match the data's edge rendering
sharp_angle_deg: 40.0
n_metric_points: 500
sym_step_deg: 1.0
add_threshold: 0.1        # ADD success at 10 % of the diameter (paper)
add_s_threshold: 0.01     # ADD-S success at 1 % of the diameter (paper)
scheduler_interval: epoch
scheduler_monitor: null
init_checkpoint: null     # e.g. runs/refine_pretrain/checkpoints/last.ckpt: start from pre-trained weights
crop_size: ${data.crop_size}       # for make_refiner (inference on full images)
crop_pad: ${data.refine_crop_pad}
crop_box: ${data.refine_crop_box}   # pose | observed: how make_refiner crops (as the data did)
# Phase 2 normalises with phase 1's running batch-norm statistics in training too: its unrolled iterations' inputs
# differ in kind, and batch statistics made training and test disagree (docs/accuracy.md, convergence study, "Session 15").
freeze_bn_in_phase2: true
