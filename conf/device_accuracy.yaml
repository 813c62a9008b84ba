# `bash scripts/device_accuracy.sh OUT_DIR [key=value ...]`: the prepared GPU run (issue 15). It is `kspecpose demo`
# (conf/demo.yaml) at the paper's sizes: generate a train and a test split, train detect -> rough -> refine_pretrain
# -> refine for a wall-clock budget each, evaluate the cascade and the training-free cascade, and write a summary,
# the tables and a few figures to OUT_DIR. Sized for at most 8 minutes on one H100 with 16 CPU cores.
defaults:
  - demo
  - _self_

# Data, checkpoints and training runs: scratch space, never under OUT_DIR (nothing large goes there).
work_dir: ${oc.env:TMPDIR,/tmp}/kspecpose_device
data_root: ${work_dir}/data
checkpoint_dir: ${work_dir}/checkpoints
output_dir: ${work_dir}/outputs
experiment: paper
stages: [detect, rough, refine_pretrain, refine]
train_scenes: 250
test_scenes: 6
images_per_scene: 4
num_workers: 15           # generator processes
loader_workers: 12        # DataLoader workers per training stage
evaluate_images: 24
render_backend: auto      # gl | torch | auto (gl when a headless OpenGL context can be made, else torch)
# Wall-clock training budget per stage, s (Lightning max_time). When generation or an earlier stage ran long, the
# stages still to run share what is left of deadline_s (from the script's start) minus reserve_s (evaluation and
# figures), in these proportions, but get at least min_stage_s each.
budget_s:
  detect: 60
  rough: 90
  refine_pretrain: 45
  refine: 90
deadline_s: 480
reserve_s: 100
min_stage_s: 15
# A stage that starts from another stage's weights (model.init_checkpoint), when that checkpoint exists.
init_from:
  refine: refine_pretrain
# Every stage: no progress bars (the log is read back), 60 held-out training images for validation.
common_train_overrides:
  - data.num_workers=${loader_workers}
  - data.num_val=60
  - callbacks.progress_bar=null
  - +trainer.enable_progress_bar=false
  - trainer.log_every_n_steps=10
# max_epochs sizes the cosine LR schedules of detect and rough to about what the budget reaches on an H100;
# the refiner validates 4 times an epoch so that the IoU gate is read often; a refiner that starts from
# refine_pretrain short of the paper's 85 % gate opens phase 2 at the first validation after 50 steps.
train_overrides:
  detect: [trainer.max_epochs=8]
  rough: [trainer.max_epochs=6]
  refine_pretrain: [trainer.max_epochs=1000, +trainer.val_check_interval=0.25]
  refine: [trainer.max_epochs=1000, +trainer.val_check_interval=0.25, callbacks.iou_gate.max_phase1_steps=50]
generate_overrides: [progress=false]
evaluate_overrides: []
template_table: true
