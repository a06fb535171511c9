# A tiny run for tests, demos and the SLURM checks: a 2-layer, 64-wide model on a small curated set,
# a few seconds per epoch on one CPU core. Make the data first (a synthetic recording, curated):
#   curate synth --out data/synthetic-recording --frames 14 --sequences 00 01
#   curate --dataset synthetic --root data/synthetic-recording --out data/synthetic --workers 1 \
#          --set features.voxel_size=0.5 --set keyframes.min_distance=0.5
#   rap-train --config configs/tiny.yaml
# Other data or places: rap-train --config configs/tiny.yaml data.manifests='[{path: DIR}]' out_dir=DIR
data:
  manifests:
    - {path: data/synthetic, weight: 1.0}
  max_tokens: 1500
  loader_workers: 0
model:
  name: tiny
optim:
  # Not the reference grouping: the embedded data's descriptors are raw FPFH histograms (norm ~230, where
  # RAP's MiniSpinNet descriptors have norm 1), and Muon's fixed-size steps on the input projection then
  # stall the run (val loss 1.07 after 120 steps, 0.53 with hidden-only; with unit-norm descriptors the
  # reference grouping learns faster than hidden-only: 0.21 against 0.27).
  groups: hidden-only
  matrix_lr: 0.02
  vector_lr: 0.002
  milestones_epochs: [30]
  warmup_steps: 2
  ema_decay: 0.9
loop:
  epochs: 40
  log_every: 1
  val_every: 20
  ckpt_every_steps: 10
  keep_last: 2
  max_bad_steps: 3
  preempt_exit_timeout_s: 60
  progress: false
validation:
  loss_samples: 8
  sampling_samples: 2
  steps: 4
seed: 0
out_dir: runs/tiny
device: cpu
