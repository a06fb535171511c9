#!/usr/bin/env bash
# Set up and run the main job on the embedded default: a synthetic LiDAR recording is written,
# curated into scan and submap samples (shards + manifest + report PNGs), and read back.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-demo_out}
PY=${PYTHON:-python3}
curate synth --out "$OUT/recording" --frames 80 --sequences 00 01 --seed 0
curate --dataset synthetic --root "$OUT/recording" --out "$OUT/curated" --kind both --seed 0
curate inspect "$OUT/curated"
