#!/usr/bin/env bash
# Everything a fresh machine needs (Debian/Ubuntu, Python >= 3.10, root or sudo for apt).
# Idempotent: what is already installed is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# open3d's wheel links libusb-1.0 (a system library pip cannot provide).
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0
fi
# torch first, pinned: on a CPU-only machine 2.13.0 is the CPU build; any other request pulls a
# multi-GB CUDA build. Set TORCH_SPEC to choose another build (e.g. on a GPU cluster).
if ! $PY -c "import torch" 2>/dev/null; then
  $PY -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
fi
$PY -m pip install -q -e ".[dev]"
