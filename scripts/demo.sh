#!/usr/bin/env bash
# Set up and run the main job on the embedded default, end to end:
#   a synthetic robot recording (ray-cast town, 64 beams, ~120k points per motion-distorted sweep; two ROS2
#   bags with mcap storage: PointCloud2 with per-point time, /tf, /tf_static, odometry, IMU)
#   -> curated scan and submap samples (poses from /tf, sweeps deskewed; shards + manifest + report PNGs)
#   -> beside it, the embedded indoor recording (a procedural room seen by a moving depth camera, TUM RGB-D
#      layout) curated as depth-camera scan samples (--source tum, gravity from the fitted floor)
#   -> a tiny RAP model trained for a few steps on the mixture of the two (sequence 00 and the indoor room's
#      training samples; data.manifests weights: the indoor set drawn twice per epoch)
#   -> exported (native and RAP formats)
#   -> used to register the held-back samples of sequence 01, with the paper's metrics printed.
# Usage: bash scripts/demo.sh [OUT_DIR]   (default demo_out; re-running resumes / reuses what is there)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh   # the virtualenv: the CLIs below run inside it
OUT=${1:-demo_out}
WORKERS=$(nproc)

for SEQ in 00 01; do
  [ -f "$OUT/recording/$SEQ/metadata.yaml" ] || curate synth --container ros2-mcap --distorted --out "$OUT/recording/$SEQ" \
                                                        --sequences "$SEQ" --frames 40 --seed 0
done
curate --dataset synthetic --source rosbag --root "$OUT/recording" --out "$OUT/curated" --kind both --seed 0 --workers "$WORKERS" \
       --set submap.search.f_max=8 --set output.store_dense=true
curate inspect "$OUT/curated"

[ -f "$OUT/recording-indoor/room/truth.json" ] || curate synth --indoor --out "$OUT/recording-indoor" --frames 16 --seed 0
# 5 cm voxels: the rgbd preset's 2 cm cost 6x the descriptor time of this small demo.
curate --dataset rgbd --source tum --root "$OUT/recording-indoor" --out "$OUT/curated-indoor" --kind scan --seed 0 \
       --workers "$WORKERS" --intrinsics 262.5 262.5 159.5 119.5 \
       --set features.voxel_size=0.05
curate inspect "$OUT/curated-indoor"

rap-train --config configs/tiny.yaml --resume auto \
          "data.manifests=[{path: $OUT/curated, weight: 1.0}, {path: $OUT/curated-indoor, weight: 2.0}]" "out_dir=$OUT/run" \
          loop.epochs=6 loop.val_every=0 data.max_tokens=4000
rap-export "$OUT/run" --format native --out "$OUT/export/native"
rap-export "$OUT/run" --format rap --out "$OUT/export/rap_checkpoint.pt"
rap-eval "$OUT/export/rap_checkpoint.pt" --manifest "$OUT/curated" --split val --samples 8
echo "demo: curated data in $OUT/curated and $OUT/curated-indoor (reports: */report), run in $OUT/run, models in $OUT/export"
