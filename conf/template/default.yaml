# The training-free cascade (`PoseEstimator(objects, rough="template", template=...)`, `kspecpose evaluate mode=template`):
# template hypotheses -> pose NMS -> EdgeAlign -> look-alike turns -> a rod's tilts -> spins about a near-symmetry axis -> EdgeAlign at rising
# crop sizes -> verification.
# Fields of kspecpose.coarse.CascadeSettings / VerifySettings / MatchSettings; omitted ones keep the code's defaults.
cascade:
  n_templates: 40        # template matches read per box
  n_hypotheses: 6        # distinct (pose NMS up to symmetry) hypotheses refined per box
  nms_deg: 25.0
  n_keep: 2              # hypotheses kept after each verification
  spin_step_deg: 20.0    # spins about the near-symmetry axis (0: none)
  turn_orders: [2, 3, 4, 6]  # look-alike turns about near n-fold axes (an L turned half-way round), each kept
                         # hypothesis turned, aligned and verified ([]: none); docs/accuracy.md, "Look-alike turns"
  tilt_deg: [15, 35]     # a rod-like part's kept hypotheses also tilted +-each angle out of the image plane at the
                         # depth that keeps its projected length ([]: none; GT boxes, the shaft's ADD-S@0.1d +3 / -0
                         # and +5 / -3 on two splits; docs/accuracy.md, session 28)
  tilt_top: 2            # the best this many kept hypotheses of each box are tilted
  tilt_elongation: 2.0   # rod-like: extent along the main axis >= this x the extent across
  verify_templates: false  # true: the template matches ranked by the verification before the pose NMS (a gain on the
                         # L-bracket, a loss on the built-in parts, 1.5x the time; docs/accuracy.md)
  coarse_crop: 96        # first EdgeAlign crop, px
  crop_sizes: [160, 256] # fine EdgeAlign crops, rising
  align_box_weight: 0.3  # exact boxes (boxes=gt): EdgeAlign's cost per px by which the box reaches past the pose's outline
                         # (0: off; with box_tolerance 0.2, GT boxes ADD-S@0.1d +2.7 to +9.5 points; docs/accuracy.md, session 27)
  align_color_edges: false  # true: EdgeAlign reads Canny edges of the colour gradient, not of the grey level
  align_min_brightness: 0.7  # as verify.min_brightness, for EdgeAlign
  align_blur_reference: 0.5  # as verify.blur_reference, for EdgeAlign
  align_deblur_nsr: 0.0      # as verify.deblur_nsr, for EdgeAlign
  fine_guard: false      # true: a fine alignment that does not verify better than its start is undone (no gain measured)
  duel_top: 0            # e.g. 6: each choice re-ranks the best few hypotheses on the edges where they differ (no gain measured)
  identify_top: 2        # PoseEstimator.identify: objects per box given the whole cascade after a coarse screen (0: all)
  rebox_below: 0.8       # a detector's box: an answer scored below this is searched again from its own box, the better
                         # kept (0: never; held-out bracket split, scripts/box_errors.py: a third of the boxes, ADD-S 69.8 -> 73.3)
  unsearched_hypotheses: 0  # a detector's box: also this many hypotheses of the templates placed in it as given, beside
                         # the searched ones (e.g. 6; on found bracket boxes +24 / -10 poses, end to end mixed; the
                         # built-in parts unchanged under any id at 1.2x the time: off; docs/accuracy.md, sessions 22-23)
  retry_below: 0.8       # an answer scored below this is searched again with retry_hypotheses new hypotheses from
                         # retry_templates matches, the better kept (0: never, about 0.7x the time; GT boxes ADD-S@0.1d
                         # +2.1 to +3.6 points; docs/accuracy.md, session 25)
  retry_templates: 80
  retry_hypotheses: 6
  retry_margin: 0.05     # the retry goes past its coarse stage only where a new hypothesis scores within this of the answer
  retry_taken_deg: 10.0  # a match is new when more than this from each of the first run's hypotheses (held-out bracket: +16 / -4 against +9 / -4 at 25)
  label_trust: 0.6       # a detector label at least this sure is kept; below, its best identify_top labels are verified
                         # (calib split, benchmarks/detector_curve.py --trust-sweep: 71.1 % right at 0.6-0.9, 65.9 % labels alone)
  reidentify_below: 0.0  # a detector's box whose answer under its label(s) verifies below this is also run as the
                         # other parts (the best identify_top by the coarse stage), the better kept (0: never; docs/accuracy.md)
  max_boxes: 8           # boxes posed at a time: memory grows ~60 MB per box, speed hardly (0: all at once; BENCHMARKS.md)
verify:
  crop_size: 160         # verification crop, px: small features are several px wide
  tolerance: 1.5         # px of the crop
  weight_forward: 1.0    # model edges explained by image edges
  weight_backward: 1.0   # image edges inside the silhouette explained by the model
  weight_silhouette: 1.0
  box_tolerance: 0.2     # an exact box (boxes=gt) reaching past a pose's silhouette by 20 % of its side costs raw x 1/e:
                         # the box holds the outline a lit side hides from the edges (0: off; docs/accuracy.md, session 27)
  found_box_tolerance: 0.0  # the same for a detector's boxes (0: off)
  color_edges: false     # true: Canny on the crop's colour gradient (an outline that differs in hue, not brightness)
  min_brightness: 0.7    # a crop whose 99th-percentile grey level is below this is brightened to it before Canny (at most 4x):
                         # an underexposed photo gives a well-exposed one's edges (a third of the exposure: ADD-S 67.1 -> 79.8 %,
                         # clean images within noise; docs/accuracy.md, session 30). 0: off
  blur_reference: 0.5    # px: a crop whose edges are blurrier (kspecpose.edges.estimate_blur) than a sharp image's of this
                         # blur has its gradients raised to a sharp edge's peak before Canny (kspecpose.edges.blur_gain, at most 3x):
                         # defocus sigma 1 px ADD-S 68.8 -> 74.4 %, clean images and val2 within noise; docs/accuracy.md,
                         # session 31. 0: off
  deblur_nsr: 0.0        # > 0: a crop whose blur is round (a defocus, not a motion; kspecpose.edges.deblur_round) is
                         # deconvolved by the blur beyond blur_reference (Wiener, this noise-to-signal ratio) instead of gained. 0: off
  calibration: [4.34, 0.456]  # score = sigmoid(a (raw - b)): scripts/calibrate_verifier.py on a generated calib split
  working_range: auto    # [z_min, z_max] mm: the depths at which your camera sees the parts; a pose outside verifies 0,
                         # and a detector's box answered outside it is tried as the other parts. auto (kspecpose
                         # evaluate): a split written by kspecpose generate, its camera distances / and x 1.5; another
                         # dataset, none. null: none (docs/accuracy.md, detector section, session 19)
match:
  color_edges: false     # as verify.color_edges, for the template match
  min_brightness: 0.7    # as verify.min_brightness, for the template match
  blur_reference: 0.5    # as verify.blur_reference, for the template match
  deblur_nsr: 0.0        # as verify.deblur_nsr, for the template match
  search_shift: 0.04     # a detector's box: each template also tried 4 % of the box's side off its centre (3 x 3) ...
  search_scale: 0.08     # ... and at 1 +- 8 % of its size; boxes=gt (exact boxes) places them as given
                         # (scripts/box_errors.py on the L-bracket: ADD-S@0.1d 62.9 -> 69.0 % from the detector's boxes)
templates: {}
