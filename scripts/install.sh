#!/usr/bin/env bash
# Installs kspecpose and what it needs on a fresh Debian/Ubuntu machine (run as root for the apt steps):
# the headless-OpenGL system packages, then a project virtual environment ($VENV, default .venv) holding torch and
# `pip install -e ".[dev]"`. Debian 12+ and Ubuntu 23.04+ mark the system Python externally managed (PEP 668), so
# pip refuses to install into it; the venv sidesteps that.
# PYTHON=/path/to/python installs into that interpreter instead (your own venv or conda env) and makes no .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
BASE_PYTHON=${BASE_PYTHON:-python3}

# apt-get install the given packages as root, or stop with the command to run.
apt_install() {
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@"
  else
    echo "install.sh: missing system packages $*; run as root or: sudo apt-get install $*" >&2
    exit 1
  fi
}

# Headless OpenGL (EGL + Mesa llvmpipe on CPU machines) for the default renderer backend.
pkgs=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri)
missing=()
for p in "${pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  apt_install "${missing[@]}"
fi

if [ -n "${PYTHON:-}" ]; then
  PY=$PYTHON
else
  PY=$VENV/bin/python
  # A venv without a working pip (e.g. left half-made by a failed `python3 -m venv`) is made again.
  if ! "$PY" -m pip --version >/dev/null 2>&1; then
    rm -rf "$VENV"
    if ! "$BASE_PYTHON" -m venv "$VENV"; then
      # Debian/Ubuntu ship venv's ensurepip separately, in python3-venv (python3.X-venv).
      rm -rf "$VENV"
      ver=$("$BASE_PYTHON" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
      venv_pkgs=(python3-venv)
      if apt-cache show "python$ver-venv" >/dev/null 2>&1; then venv_pkgs+=("python$ver-venv"); fi
      apt_install "${venv_pkgs[@]}"
      "$BASE_PYTHON" -m venv "$VENV"
    fi
    echo "install.sh: made the virtual environment $VENV (from $BASE_PYTHON)"
  fi
fi

# The torch pair is installed first and pinned so that no resolver swaps it.
"$PY" -m pip install -q torch==2.14.1 torchvision==0.29.1
"$PY" -m pip install -q -e ".[dev]"
