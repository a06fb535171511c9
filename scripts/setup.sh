#!/usr/bin/env bash
# Everything a fresh machine needs (Debian/Ubuntu, Python >= 3.10, root or sudo for apt).
# Idempotent: what is already installed is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
apt_packages=()
# open3d's wheel links libusb-1.0 (a system library pip cannot provide).
ldconfig -p 2>/dev/null | grep -q libusb-1.0 || apt_packages+=(libusb-1.0-0)
# A real one-node SLURM for tests/test_slurm.py (../shared/tools/local-slurm.sh starts it);
# SKIP_SLURM=1 leaves it out (those tests then skip).
if [ -z "${SKIP_SLURM:-}" ] && { ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; }; then
  apt_packages+=(slurm-wlm munge)
fi
if [ ${#apt_packages[@]} -gt 0 ]; then
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${apt_packages[@]}"
fi
# torch first, pinned: on a CPU-only machine 2.13.0 is the CPU build; any other request pulls a
# multi-GB CUDA build. Set TORCH_SPEC to choose another build (e.g. on a GPU cluster).
if ! $PY -c "import torch" 2>/dev/null; then
  $PY -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
fi
$PY -m pip install -q -e ".[dev]"
