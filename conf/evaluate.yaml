# `kspecpose evaluate [overrides]`: score the cascade (or one stage) on a BOP split.
# mode: cascade (detect -> rough -> refine [-> edge_align]), rough (GT boxes, no refiner),
#       template (the training-free cascade, conf/template/; boxes=gt or boxes=detector, no pose training),
#       refine / edge_align / refine+edge_align (the paper's noisy-init protocol, §V-C),
#       results (score a BOP19 results file, any method's, with these tables: results=PATH).
defaults:
  - template: default
  - _self_

mode: cascade
data_root: data/builtin
split: test
objects: null            # null: every object of the dataset's models folder
checkpoint_dir: checkpoints
boxes: detector          # cascade and template: detector | gt
score_threshold: null    # boxes=detector: detections below it are dropped (null: the detector checkpoint's own)
detector_inference:      # boxes=detector, a CenterNet: how it runs (CenterNet.set_inference); null: the checkpoint's own
  test_scales: null      # e.g. [1.0, 1.5, 2.0]
  box_voting: null       # true: each kept box is the score-weighted mean of the boxes it suppressed across the scales
  vote_iou: null
  test_flip: null        # true: each scale also on the mirrored image (2x the time)
  nms_thresh: null
hidden_below: 0.15        # drop a pose less than this share of whose silhouette lies in front of the image's other poses (0: keep all)
identifier: true         # boxes=detector: label the boxes with checkpoint_dir/identify.ckpt (stage=identify) when it exists
box_refiner: true        # boxes=detector: read each box again with checkpoint_dir/box_refine.ckpt (stage=box_refine) when it exists
results: null           # mode=results: a BOP19 results CSV to score (matched to the GT as bop_toolkit matches)
predict_only: false      # cascade only: write results_bop19.csv without scoring (splits without scene_gt.json)
known_counts: false      # boxes=detector: each image's contents are known (BOP19's targets: its instances >= 10 % visible;
                         # predict_only: data_root/test_targets_bop19.json): boxes posed as the counted parts, at most that many of each
n_iter: null             # refiner iterations (null: the checkpoint's setting)
edge_align: false        # cascade only: run EdgeAlignRefiner after the refiner
template_refiner: false  # template only: then run checkpoint_dir/refine.ckpt (iterations.csv: template step 0, then each
                         # refiner iteration; table.md: the final pose, the refiner's kept only where it verifies better)
render_backend: torch
noise:
  rot_sigma: 0.3         # rad
  xy_sigma: 10.0         # mm
  z_sigma: 80.0          # mm
  min_depth_ratio: 0.5
max_images: null
min_visib_fract: 0.3
num_points: 1000
add_threshold: 0.1
add_s_threshold: 0.01
seed: 0
device: null
workers: 1               # cascade / rough / template: processes that estimate the images side by side, each with
                         # (torch threads) / workers threads (2 on 2 cores: about 1.8x the images per hour, BENCHMARKS.md)
resume: true             # read back the images a stopped run with the same settings estimated (output_dir/.journal)
output_dir: eval/${mode}
title: null
