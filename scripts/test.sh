#!/usr/bin/env bash
# Set up (scripts/setup.sh: the virtualenv) and run the whole test suite inside it: tests/unit and
# tests/integration (arguments go to pytest, e.g. `bash scripts/test.sh tests/unit`).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec python -m pytest -q "$@"
