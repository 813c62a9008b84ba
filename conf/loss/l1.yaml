# Refiner losses with the 3D point matching L_3Dpm (mean L1) as the pose term (Table III "L1 loss").
name: l1
symmetric: false          # true: minimum over the object's symmetry transforms
n_points: 1000
weights:
  pose: 1.0
  flow: 0.1
  mask: 1.0
mask_kind: bce+dice  # as loss=cosine: the Table III ablation changes the pose term only
flow_scale_weights: [0.32, 0.08, 0.02, 0.01, 0.005]
normalize_by_diameter: true   # point distances in diameters, so parts of all sizes weigh alike
sym_step_deg: 5.0
center: origin
