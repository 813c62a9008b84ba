#!/usr/bin/env bash
# Fetch, where pip reaches PyPI, the wheels that a GPU machine without network needs for
# scripts/device_accuracy.sh (KSPECPOSE_WHEELS=DIR): the packages kspecpose imports that a stock CUDA + PyTorch
# image lacks, at the versions installed here, for CPython $PY_VERSION on x86-64 Linux. torch, torchvision, numpy,
# scipy, Lightning, torchmetrics, scikit-image, OpenCV and matplotlib are taken from the machine's own image.
#
#   bash scripts/device_wheels.sh .whl            # then, there: KSPECPOSE_WHEELS=.whl bash scripts/device_accuracy.sh OUT
set -euo pipefail
DIR=${1:?usage: scripts/device_wheels.sh DIR}
PY_VERSION=${PY_VERSION:-3.12}
PACKAGES=(kornia kornia_rs hydra-core omegaconf antlr4-python3-runtime trimesh manifold3d rtree moderngl glcontext pycocotools)
mkdir -p "$DIR"
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_24_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  platforms+=(--platform "$p")
done
for pkg in "${PACKAGES[@]}"; do
  ver=$(python3 -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" "$pkg")
  # A package published as source only (antlr4-python3-runtime 4.9.3) is pure Python: its wheel is built here.
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PY_VERSION" --implementation cp \
    "${platforms[@]}" -d "$DIR" "$pkg==$ver" 2>/dev/null || python3 -m pip wheel -q --no-deps -w "$DIR" "$pkg==$ver"
done
ls -l "$DIR"
