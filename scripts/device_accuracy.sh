#!/usr/bin/env bash
# The prepared GPU run (issue 15): train every stage at the paper's sizes on freshly generated data, evaluate the
# cascade and the training-free cascade, and write a summary, the tables and a few figures to OUT_DIR, printing
# where the time went. Sized for at most 8 minutes on one H100 with 16 CPU cores (conf/device_accuracy.yaml).
#
#   bash scripts/device_accuracy.sh OUT_DIR [--tiny] [key=value ...]
#     --tiny (or KSPECPOSE_DEVICE_TINY=1): the same steps in miniature, about a minute on a CPU
#     key=value: overrides of conf/device_accuracy.yaml, e.g. budget_s.rough=120 work_dir=/scratch/run
#
# Installing: nothing when the interpreter ($PYTHON, default python3) already imports what kspecpose needs (the
# repository itself goes on PYTHONPATH). Else, with KSPECPOSE_WHEELS=DIR, the wheels in DIR are installed offline
# (no index, no dependencies) into $KSPECPOSE_SITE (default /tmp/kspecpose_site) beside the interpreter's own
# torch: that is how a machine without network gets them (scripts/device_wheels.sh DIR fetches them where pip
# works). Else scripts/install.sh installs the pinned torch pair and the project.
#
# OUT_DIR gets at most 8 flat files, none over 16 MB and no checkpoint: summary.md, timings.csv, table_cascade.csv,
# table_template.csv, loss_curves.png, overlay.png, log.txt. The exit status is 1 when a step failed.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
  sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
OUT_DIR=$1
shift
mkdir -p "$OUT_DIR"
started_at=$(date +%s.%N)
PY=${PYTHON:-python3}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
# Every third-party module kspecpose imports somewhere on the run's path.
NEEDS="import torch, torchvision, kornia, pytorch_lightning, torchmetrics, pycocotools, hydra, omegaconf, trimesh, manifold3d, rtree, skimage, scipy, networkx, moderngl, matplotlib, tqdm, PIL, cv2"

if ! "$PY" -c "$NEEDS" 2>/dev/null; then
  if [[ -n ${KSPECPOSE_WHEELS:-} ]]; then
    SITE=${KSPECPOSE_SITE:-/tmp/kspecpose_site}
    echo "[device] installing $(ls "$KSPECPOSE_WHEELS"/*.whl | wc -l) wheels from $KSPECPOSE_WHEELS into $SITE"
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" "$KSPECPOSE_WHEELS"/*.whl
    export PYTHONPATH="$PYTHONPATH:$SITE"
  else
    echo "[device] installing with scripts/install.sh into $PY"
    PYTHON=$PY bash scripts/install.sh
  fi
  # Says which import is still missing, and stops.
  "$PY" -c "$NEEDS"
fi
install_s=$(python3 -c "import time; print(round(time.time() - $started_at, 1))")

set +e
"$PY" scripts/device_accuracy.py "$OUT_DIR" --started-at "$started_at" --install-seconds "$install_s" "$@" 2>&1 | tee "$OUT_DIR/log.txt"
rc=${PIPESTATUS[0]}
set -e
# The log's last MB is enough to see what failed; the whole of it could pass the 16 MB a file may have.
tail -c 1000000 "$OUT_DIR/log.txt" >"$OUT_DIR/.log.tmp" && mv "$OUT_DIR/.log.tmp" "$OUT_DIR/log.txt"
echo "[device] exit $rc; summary: $OUT_DIR/summary.md"
exit "$rc"
