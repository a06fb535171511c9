# The paper's setting (RAP, "Implementation details"): the 10-layer, 512-wide model (71.4 M parameters),
# 110,000 tokens per GPU and step, gradient clipping 0.5, U-shaped time sampling (a = 4); the optimizer
# of RAP's released training code: Muon 2e-3 (weight decay 1e-3) for every matrix, AdamW 2e-4 (betas
# 0.9, 0.95, weight decay 0.01, eps 1e-10) for the rest, the learning rates halved after epochs 400,
# 550, 700, 850 and 1000 (schedule: paper for the supplement's 200, 240, ..., 500). The paper trains
# ~120k steps on 32 A100 GPUs.
# List one curated manifest per dataset; a weight scales how many of its samples an epoch draws. An entry
# may set its own data rules (train.augment): rotation (yaw_tilt | so3 | none), max_tilt_deg, scale_jitter,
# sample_limit (per epoch); unset, object data (modelnet40) trains in SO(3), the rest as `canonical` says.
data:
  manifests:
    - {path: data/curated/kitti, weight: 1.0}
    # - {path: data/curated/nuscenes, weight: 1.0}
    # - {path: data/curated/3dmatch, weight: 2.0}
    # - {path: data/curated/modelnet40, weight: 1.0, sample_limit: 5000}
  max_tokens: 110000
  oversize: crop
  loader_workers: 6
  verify_checksums: true
model:
  name: rap_10
  activation_checkpointing: false
  cuda_bf16: true
optim:
  groups: reference      # hidden-only: Muon for the transformer's Linear weights only
  matrix_lr: 2.0e-3
  vector_lr: 2.0e-4
  muon_weight_decay: 1.0e-3
  adamw_weight_decay: 0.01
  adamw_betas: [0.9, 0.95]
  adamw_eps: 1.0e-10
  schedule: reference    # milestones [400, 550, 700, 850, 1000]; paper: [200, 240, 280, 320, 360, 400, 500]
  lr_decay: 0.5
  warmup_steps: 0        # the paper states none; e.g. 500 for a gentler start
  grad_clip: 0.5
  ema_decay: null        # the paper states none; e.g. 0.999 (then exported by default)
flow:
  time_sampler: u_shaped
  u_shaped_a: 4.0
  weighting: token
canonical:
  rotation: yaw_tilt
  max_tilt_deg: 10.0
  scale_jitter: [0.9, 1.1]
loop:
  epochs: 1100
  max_steps: 120000
  log_every: 20
  val_every: 2000
  ckpt_every_steps: 1000
  keep_last: 3
  max_bad_steps: 20
  on_bad_sample: skip
  preempt_exit_timeout_s: 90   # below the warning lead of slurm/train.sbatch (--signal=B:USR1@120)
validation:
  loss_samples: 1024
  sampling_samples: 64
  steps: 10
  n_generations: 1
seed: 0
out_dir: runs/rap_10
device: auto
