#!/usr/bin/env bash
# Set up and run the main job on the embedded default, end to end:
#   a synthetic LiDAR recording (ray-cast town, 64 beams, ~120k points per scan, two sequences)
#   -> curated scan and submap samples (shards + manifest + report PNGs)
#   -> a tiny RAP model trained for a few steps on sequence 00
#   -> exported (native and RAP formats)
#   -> used to register the held-back samples of sequence 01, with the paper's metrics printed.
# Usage: bash scripts/demo.sh [OUT_DIR]   (default demo_out; re-running resumes / reuses what is there)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-demo_out}
WORKERS=$(nproc)

[ -f "$OUT/recording/synthetic.json" ] || curate synth --out "$OUT/recording" --frames 40 --sequences 00 01 --seed 0
curate --dataset synthetic --root "$OUT/recording" --out "$OUT/curated" --kind both --seed 0 --workers "$WORKERS" \
       --set submap.search.f_max=8 --set output.store_dense=true
curate inspect "$OUT/curated"

rap-train --config configs/tiny.yaml --resume auto "data.manifests=[{path: $OUT/curated}]" "out_dir=$OUT/run" \
          loop.epochs=6 loop.val_every=0 data.max_tokens=4000
rap-export "$OUT/run" --format native --out "$OUT/export/native"
rap-export "$OUT/run" --format rap --out "$OUT/export/rap_checkpoint.pt"
rap-eval "$OUT/export/rap_checkpoint.pt" --manifest "$OUT/curated" --split val --samples 8
echo "demo: curated data in $OUT/curated (report: $OUT/curated/report), run in $OUT/run, models in $OUT/export"
