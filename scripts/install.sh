#!/usr/bin/env bash
# Installs kspecpose and what it needs on a fresh Debian/Ubuntu machine (run as root for the apt step).
set -euo pipefail
cd "$(dirname "$0")/.."

# Headless OpenGL (EGL + Mesa llvmpipe on CPU machines) for the default renderer backend.
pkgs=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri)
missing=()
for p in "${pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
  else
    echo "install.sh: missing system packages ${missing[*]}; run as root or: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
# The torch pair is installed first and pinned so that no resolver swaps it.
$PY -m pip install -q torch==2.14.1 torchvision==0.29.1
$PY -m pip install -q -e ".[dev]"
