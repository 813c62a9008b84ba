# On-the-fly synthetic data on the built-in parts: every item renders a fresh scene (seeded by seed and index).
_target_: kspecpose.data.PoseDataModule
stage: ${stage_name}
source: synthetic
root: null
objects: [pulley, housing, nut, shaft, pulley_with_screw]
crop_size: 240
batch_size: 16
num_workers: 4
pin_memory: false
num_train: 2000
num_val: 200
num_test: 200
image_size: [480, 640]   # height, width
scene: {}                # SceneParams overrides, e.g. {distance_range: [200, 400]}
# Refine initial-pose noise (std): the paper's ablation protocol, 0.3 rad, 10 mm in x/y, 80 mm in depth.
rot_sigma: 0.3
xy_sigma: 10.0
z_sigma: 80.0
min_depth_ratio: 0.5
max_depth_ratio: null
# Where the refiner's training starts come from (kspecpose.data.InitMixture): the noise above, the training-free path's
# measured errors (init_errors: template, shipped; or a JSON from scripts/measure_init_errors.py), and small nudges
# (small_rot_sigma rad, small_xy_sigma / small_z_sigma mm) so that a close pose is seen to stay close. Validation and
# test use the noise above alone. experiment=paper keeps the paper's noise alone.
init_mixture: {paper: 0.5, measured: 0.3, small: 0.2}
init_errors: template
min_visib_fract: 0.3
detect_min_visib_fract: 0.1
# Detection training images: render (the source's own: full scene renders, or the BOP images) or composite
# (sprites of the parts pre-rendered once, pasted on backgrounds: kspecpose.data.composite; val/test stay the source's).
detect_images: render
# One "part" class for every object (with model.class_agnostic=true model.net.num_classes=2); the pipeline identifies
# each box by template verification.
detect_class_agnostic: false
composite:               # CompositeParams overrides, e.g. +data.composite.size_range=[20,200]
  clutter_prob: 0.0      # share of the backgrounds dense in sharp edges; 0.5 for a busy bench (docs/accuracy.md, session 33)
sprites: {}              # SpriteSettings overrides, e.g. {n_views: 128}, and cache_dir
augment: true
augment_params: {}
n_viewpoints: 64
n_inplane: 60
rough_crop_pad: 1.2
refine_crop_pad: 1.5
# The refiner's crop: observed (refine_crop_pad times the union of the start's diameter box and the part's visible box,
# jittered like a detector's in training, the detector's box at test: the paper crops by the detection, DeepIM zooms on
# the rendered and observed object) or pose (around the start alone, as until 2026-12-20). Observed crops lifted the
# mask IoU on the test crops from 0.74 to 0.82 at cpu_quick sizes (docs/accuracy.md, "Session 14").
refine_crop_box: observed
jitter_shift: 0.1
jitter_scale: 0.15
render_backend: gl
seed: ${seed}
# 0: training samples are computed as the loader asks for them. k >= 1: k differently seeded copies (other starts) of
# every rough/refine training sample are computed once at setup and held in memory (kspecpose.data.PrecomputedSamples),
# so steps stop waiting for the loader; augmentation stays fresh per batch. experiment=cpu_quick sets it for refine.
precompute_variants: 0
