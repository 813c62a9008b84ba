#!/usr/bin/env bash
# Reproduce the runs behind docs/accuracy.md: generate the held-out data of the five built-in parts, train the
# cascade and the refiner ablations for a fixed wall-clock budget each, evaluate every table with
# `kspecpose evaluate` into $OUT/eval/<run>/, and draw the figures with notebooks/ablation.ipynb.
#
#   bash scripts/accuracy_report.sh                 # the CPU budget of docs/accuracy.md
#   OUT=/data/acc DET_MIN=120 ROUGH_MIN=120 REFINE_MIN=90 TRAIN_SCENES=2000 EXPERIMENT=paper bash scripts/accuracy_report.sh
#
# Every step resumes: a finished checkpoint or evaluation folder is kept, so rerun to finish an interrupted run.
# To redo a training run delete both $OUT/checkpoints/<run>/ and $OUT/runs/<run>/ (the latter holds its resumable
# state, spent time included); to redo an evaluation delete $OUT/eval/<run>/.
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=$(realpath -m "${OUT:-accuracy_run}")
DATA=$OUT/data
CKPT=$OUT/checkpoints
EVAL=$OUT/eval
TRAIN_SCENES=${TRAIN_SCENES:-250}
TEST_SCENES=${TEST_SCENES:-20}
IMAGES_PER_SCENE=${IMAGES_PER_SCENE:-4}
WORKERS=${WORKERS:-2}
EXPERIMENT=${EXPERIMENT:-cpu_quick}
# Wall-clock training budget per run, minutes (Lightning's max_time; the epoch counts only size the LR schedules).
DET_MIN=${DET_MIN:-20}
DET_EPOCHS=${DET_EPOCHS:-3}
ROUGH_MIN=${ROUGH_MIN:-15}
ROUGH_EPOCHS=${ROUGH_EPOCHS:-12}
REFINE_MIN=${REFINE_MIN:-10}
# Validate (and let the IoU gate look at val/mask_iou) this often: a fraction of an epoch or a batch count.
REFINE_VAL_EVERY=${REFINE_VAL_EVERY:-0.5}
# Phase 1 (flow + mask) ends at the IoU gate or, failing that, at the first validation after this many steps, so
# that the pose head trains within the budget (the paper's 85 % gate needs far more than a CPU budget).
REFINE_PHASE1_STEPS=${REFINE_PHASE1_STEPS:-300}
FIG_DIR=${FIG_DIR:-docs/images/accuracy}
mkdir -p "$OUT"
LOG=$OUT/steps.log

step() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$LOG"; }
budget() { printf '00:%02d:%02d:00' $(($1 / 60)) $(($1 % 60)); }

step "generate: $TRAIN_SCENES train + $TEST_SCENES test scenes x $IMAGES_PER_SCENE images"
kspecpose generate output_dir="$DATA" split=train num_scenes="$TRAIN_SCENES" images_per_scene="$IMAGES_PER_SCENE" seed=0 num_workers="$WORKERS"
kspecpose generate output_dir="$DATA" split=test num_scenes="$TEST_SCENES" images_per_scene="$IMAGES_PER_SCENE" seed=1000 num_workers="$WORKERS"

# train RUN STAGE MINUTES [overrides...]: writes $CKPT/RUN/STAGE.ckpt once, resuming from the run's last.ckpt.
train() {
  local run=$1 stage=$2 minutes=$3
  shift 3
  if [[ -f $CKPT/$run/$stage.ckpt ]]; then
    step "train $run: $CKPT/$run/$stage.ckpt exists, kept"
    return
  fi
  step "train $run (stage=$stage, $minutes min): $*"
  local t0=$SECONDS
  python train.py stage="$stage" experiment="$EXPERIMENT" data=bop data.root="$DATA" \
    checkpoint_dir="$CKPT/$run" paths.output_dir="$OUT/runs/$run" ckpt_path=last \
    +trainer.max_time="'$(budget "$minutes")'" "$@" 2>&1 | tee "$OUT/train_$run.log" | grep -E '^(val/|checkpoint)|Error|error' || true
  [[ -f $CKPT/$run/$stage.ckpt ]] || { step "train $run failed: see $OUT/train_$run.log"; exit 1; }
  step "train $run done in $(((SECONDS - t0) / 60)) min"
}

train detect detect "$DET_MIN" trainer.max_epochs="$DET_EPOCHS"
train rough rough "$ROUGH_MIN" trainer.max_epochs="$ROUGH_EPOCHS"
# The refiner variants (paper Tables II and III) each get the same budget from scratch; the full model spends
# part of it in phase 1 (flow + mask until the IoU gate), the ones without a mask head start in phase 2.
refine_common=(trainer.max_epochs=1000 +trainer.val_check_interval="$REFINE_VAL_EVERY" callbacks.iou_gate.max_phase1_steps="$REFINE_PHASE1_STEPS")
train refine_cosine refine "$REFINE_MIN" "${refine_common[@]}" loss=cosine
train refine_l1 refine "$REFINE_MIN" "${refine_common[@]}" loss=l1
train refine_no_flow refine "$REFINE_MIN" "${refine_common[@]}" loss=cosine model.net.use_flow=false
train refine_no_mask refine "$REFINE_MIN" "${refine_common[@]}" loss=cosine model.net.use_mask=false
train refine_no_both refine "$REFINE_MIN" "${refine_common[@]}" loss=cosine model.net.use_flow=false model.net.use_mask=false

# The cascade's refiner trains longer: refine_cosine continued (from its last.ckpt, spent time included) to
# REFINE_LONG_MIN minutes in all; 0 skips it and the cascade uses refine_cosine.
REFINE_LONG_MIN=${REFINE_LONG_MIN:-30}
cascade_refiner=refine_cosine
if ((REFINE_LONG_MIN > REFINE_MIN)); then
  [[ -d $OUT/runs/refine_cosine_long || -f $CKPT/refine_cosine_long/refine.ckpt ]] || cp -r "$OUT/runs/refine_cosine" "$OUT/runs/refine_cosine_long"
  train refine_cosine_long refine "$REFINE_LONG_MIN" "${refine_common[@]}" loss=cosine
  cascade_refiner=refine_cosine_long
fi

# The cascade's checkpoint folder: detector, rough stage and the cosine refiner (the paper's choice).
mkdir -p "$CKPT/cascade"
for f in detect/detect rough/rough $cascade_refiner/refine; do
  ln -sf "$(realpath "$CKPT/$f.ckpt")" "$CKPT/cascade/$(basename "$f").ckpt"
done

# evaluate RUN [overrides...]: writes $EVAL/RUN/ (table.md, table.csv, ...) once.
evaluate() {
  local run=$1
  shift
  if [[ -f $EVAL/$run/table.csv ]]; then
    step "evaluate $run: exists, kept"
    return
  fi
  step "evaluate $run: $*"
  local t0=$SECONDS
  kspecpose evaluate data_root="$DATA" split=test output_dir="$EVAL/$run" title="$run" "$@" 2>&1 | tee "$OUT/eval_$run.log" | grep -v -E '^\s*$|it/s|s/it' || true
  [[ -f $EVAL/$run/table.csv ]] || { step "evaluate $run failed: see $OUT/eval_$run.log"; exit 1; }
  step "evaluate $run done in $((SECONDS - t0)) s"
}

# Table I: the full cascade (detector boxes), and the same pose stages from GT boxes.
evaluate cascade mode=cascade checkpoint_dir="$CKPT/cascade" boxes=detector
evaluate cascade_gt_boxes mode=cascade checkpoint_dir="$CKPT/cascade" boxes=gt
evaluate cascade_gt_boxes_edge_align mode=cascade checkpoint_dir="$CKPT/cascade" boxes=gt edge_align=true
evaluate rough mode=rough checkpoint_dir="$CKPT/cascade"
# Tables II and III and the iteration curve: the paper's noisy-init protocol (GT + 0.3 rad, 10 mm, 80 mm).
for run in refine_cosine refine_l1 refine_no_flow refine_no_mask refine_no_both; do
  evaluate "$run" mode=refine checkpoint_dir="$CKPT/$run"
done
[[ $cascade_refiner == refine_cosine ]] || evaluate "$cascade_refiner" mode=refine checkpoint_dir="$CKPT/$cascade_refiner"
evaluate edge_align mode=edge_align
evaluate "$cascade_refiner+edge_align" mode=refine+edge_align checkpoint_dir="$CKPT/$cascade_refiner"

# Overlays of the cascade's poses on the first test images (detector boxes, as in Table I).
mkdir -p "$FIG_DIR"
for im in 0 1 2; do
  out=$FIG_DIR/overlay_cascade_$im.png
  [[ -f $out ]] || kspecpose predict "$DATA/test/000000/rgb/$(printf %06d "$im").jpg" --K "$DATA/test/000000/scene_camera.json:$im" \
    --checkpoint-dir "$CKPT/cascade" --out "$out" | tail -n 8 || step "overlay of test image $im failed"
done

step "figures: notebooks/ablation.ipynb -> $FIG_DIR"
KSPECPOSE_EVAL_DIR=$(realpath "$EVAL") KSPECPOSE_FIG_DIR=$(realpath -m "$FIG_DIR") python - "$OUT/ablation.executed.ipynb" <<'PY'
import sys
import nbformat
from nbclient import NotebookClient
nb = nbformat.read("notebooks/ablation.ipynb", as_version=4)
NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": "notebooks"}}).execute()
nbformat.write(nb, sys.argv[1])
PY
step "done: tables in $EVAL/*/table.md, figures in $FIG_DIR"
