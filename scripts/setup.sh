#!/usr/bin/env bash
# Everything a fresh machine needs (Debian/Ubuntu, Python >= 3.10, root or sudo for apt), installed into a
# virtualenv, never into the system's site-packages:
#   - an active virtualenv ($VIRTUAL_ENV) is used as it is; else $VENV; else .venv in the repository;
#   - system libraries by apt (libusb for open3d; slurm-wlm + munge for the SLURM tests, SKIP_SLURM=1 skips);
#   - torch first where it is missing (TORCH_SPEC, default torch==2.13.0: the CPU build on a CPU-only
#     machine; set TORCH_SPEC to install another build), then the project with its training and test
#     extras (`pip install -e ".[dev]"`).
# Idempotent and fast on a second run: the project is installed again only when pyproject.toml or the
# checkout changed, torch only when missing or TORCH_SPEC is set. Run it with bash, then `source .venv/bin/activate`; scripts/demo.sh and scripts/test.sh source
# it, so they run inside the virtualenv.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PYTHON:-python3}
VENV=${VIRTUAL_ENV:-${VENV:-$PWD/.venv}}

"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || { echo "setup: need Python >= 3.10 ($PY is $("$PY" -V 2>&1))" >&2; exit 1; }

SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
apt_packages=()
# open3d's wheel links libusb-1.0 (a system library pip cannot provide).
ldconfig -p 2>/dev/null | grep -q libusb-1.0 || apt_packages+=(libusb-1.0-0)
# A real one-node SLURM for the SLURM tests (../shared/tools/local-slurm.sh starts it).
if [ -z "${SKIP_SLURM:-}" ] && { ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; }; then
  apt_packages+=(slurm-wlm munge)
fi
# Debian's python3 makes virtualenvs only with python3-venv (ensurepip).
"$PY" -c 'import ensurepip' 2>/dev/null || apt_packages+=(python3-venv)
if [ ${#apt_packages[@]} -gt 0 ]; then
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${apt_packages[@]}"
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
# torch first, and only when asked for (TORCH_SPEC) or missing: any other request, or a dependency pulling it
# in, downloads a multi-GB CUDA build; a GPU cluster's own torch build is left alone.
if [ -n "${TORCH_SPEC:-}" ] || ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  # shellcheck disable=SC2086  # word-split on purpose: TORCH_SPEC may carry pip options (--index-url ...)
  "$VENV/bin/python" -m pip install -q ${TORCH_SPEC:-torch==2.13.0}
fi
stamp="$VENV/.rap-train-setup"
want="$PWD $(sha256sum pyproject.toml)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
  printf '%s' "$want" > "$stamp"
fi
echo "setup: ready in $VENV (to use the CLIs: source $VENV/bin/activate)"
# shellcheck disable=SC1091
source "$VENV/bin/activate"
