# The prepared GPU run in miniature (`bash scripts/device_accuracy.sh OUT_DIR --tiny`): the same steps on a few
# 128x96 images, two training steps and one validation batch per stage and tiny nets, about a minute on a CPU. Its figures mean nothing;
# it checks that the run goes through (tests/test_device_accuracy.py).
defaults:
  - device_accuracy
  - _self_

train_scenes: 2
test_scenes: 1
images_per_scene: 2
num_workers: 0
loader_workers: 0
evaluate_images: 2
render_backend: torch
budget_s:
  detect: 60
  rough: 60
  refine_pretrain: 60
  refine: 60
deadline_s: 900
reserve_s: 0
common_train_overrides:
  - data.num_workers=0
  - data.num_val=1
  - data.batch_size=2
  - data.crop_size=64
  - callbacks.progress_bar=null
  - +trainer.enable_progress_bar=false
  - trainer.log_every_n_steps=1
  - trainer.max_epochs=1
  - +trainer.limit_train_batches=2
  - +trainer.limit_val_batches=1
train_overrides:
  # The default recipe composites sprites: a handful of small ones (the full bank takes minutes to render).
  detect: [model.net.min_size=96, model.net.max_size=128, "++data.composite={size_range: [10, 40], n_backgrounds: 1}",
           "++data.sprites={n_views: 2, n_views_distractor: 0, size: 48}"]
  rough: [model.net.backbone=resnet18, model.n_metric_points=50]
  refine_pretrain: [model.net.width=0.125, model.n_iter_test=2, model.n_metric_points=50]
  refine: [model.net.width=0.125, model.n_iter_test=2, model.n_metric_points=50, callbacks.iou_gate.max_phase1_steps=1]
generate_overrides: [progress=false, width=128, height=96, "objects=[nut,shaft]", "scene.distance_range=[120,200]"]
evaluate_overrides: [num_points=50, +template.templates.n_viewpoints=16, +template.templates.n_inplane=12,
                     +template.templates.template_size=64, "template.cascade.crop_sizes=[96]",
                     template.cascade.spin_step_deg=90, template.verify.crop_size=64]
