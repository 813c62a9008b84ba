# Refiner losses with the paper's cosine point matching L_cpm as the pose term (Table III "Cosine").
name: cosine
symmetric: false          # true: minimum over the object's symmetry transforms
n_points: 1000            # the paper: the cosine loss needs generous sample points
weights:
  pose: 1.0
  flow: 0.1               # multi-scale EPE in pixels
  mask: 1.0
mask_kind: bce+dice # bce | dice | bce+dice, against the GT visible mask (bce+dice: measured faster to IoU)
flow_scale_weights: [0.32, 0.08, 0.02, 0.01, 0.005]   # finest (1/4) first, normalised to sum 1 (see refine_module)
normalize_by_diameter: true   # (L1 only) measure point distances in diameters
sym_step_deg: 5.0         # continuous-symmetry step of the symmetric loss
center: origin            # origin | bbox: the centre c of the cosine vectors
