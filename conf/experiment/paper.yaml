# @package _global_
# The paper's settings (Hu et al., §III-IV): 240x240 crops, ResNet34 rough classifier over 64 Fibonacci
# viewpoints x 60 in-plane bins, FlowNetSimple refiner on RGB || edges || mask, cosine point matching,
# flow + mask pre-training until mask IoU 85 %, iterative refinement (4 iterations at test time).
defaults:
  - override /loss: cosine
data:
  crop_size: 240
  n_viewpoints: 64
  n_inplane: 60
  rot_sigma: 0.3
  xy_sigma: 10.0
  z_sigma: 80.0
  init_mixture: null     # the paper's noisy-init protocol alone (Table III)
