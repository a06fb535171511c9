"""`rap-register`: register a user's point clouds with a RAP model from the command line.

    rap-register CKPT CLOUD CLOUD [CLOUD ...] [--descriptor fpfh|minispinnet] [--descriptor-weights FILE]
                 [--out poses.txt] [--pose-format kitti|tum|4x4] [--reference 0|anchor] [--png registered.png]
                 [--voxel-size V] [--steps K] [--generations G] [--seed S] [--device auto|cpu|cuda]

CKPT is any checkpoint rap_model.checkpoint reads (RAP's released files, RAP/Lightning training
checkpoints, exports and training checkpoints of this project); CLOUD any format the folder source
reads (curate.sources.cloud_io: .bin, .pcd, .ply, .npy). Writes one pose per cloud, in order:
reference-from-cloud, the reference being cloud 0 (default) or the anchor (the cloud with the most
keypoints); KITTI rows (3x4, 12 values a line), TUM (`time x y z qx qy qz qw`, time = the cloud's
index) or 4x4 matrices (4 lines each). `--png`: the registered clouds from the top (x-y) and the side
(x-z), one colour per cloud. Progress goes to stderr. Exit 2 on bad input (a cloud, a checkpoint, a
descriptor that does not fit the model), with one line.

This lives in curate (not rap_model) because it reads clouds with curate.sources.cloud_io; the model
side is rap_model.registration.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from rap_model.atomic_io import atomic_write, write_atomic

from .sources.cloud_io import CLOUD_SUFFIXES, read_cloud
from .sources.poses_io import matrix_to_quaternion

POSE_FORMATS = ("kitti", "tum", "4x4")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rap-register", description="Register point clouds with a RAP model.")
    p.add_argument("checkpoint", type=Path, help="model checkpoint (file or native folder)")
    p.add_argument("clouds", nargs="+", type=Path, help=f"two or more clouds ({', '.join(CLOUD_SUFFIXES)})")
    p.add_argument("--descriptor", default=None, choices=["fpfh", "minispinnet"],
                   help="local descriptor (default: the checkpoint's, else fpfh)")
    p.add_argument("--descriptor-weights", type=Path, default=None, help="MiniSpinNet weights file")
    p.add_argument("--voxel-size", type=float, default=None, help="keypoint voxel size v_d (default: from the scene size)")
    p.add_argument("--alpha-s", type=float, default=0.2, help="keypoints per occupied voxel")
    p.add_argument("--steps", type=int, default=10, help="Euler steps")
    p.add_argument("--generations", type=int, default=1, help="generations; the most rigid is kept")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="cuda runs the fast attention backends (torch varlen / flash-attn) and bf16")
    p.add_argument("--out", type=Path, default=Path("poses.txt"), help="pose file (default poses.txt)")
    p.add_argument("--pose-format", default="kitti", choices=POSE_FORMATS)
    p.add_argument("--reference", default="0", help="frame of the poses: a cloud index or 'anchor'")
    p.add_argument("--png", type=Path, default=None, help="picture of the registered clouds")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from rap_model.checkpoint import CheckpointError

    try:
        return run(args)
    except (ValueError, CheckpointError) as error:  # bad input: a cloud, a checkpoint, an option
        print(f"rap-register: error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2


def run(args) -> int:
    import torch

    from rap_model.attention import resolve_backend
    from rap_model.checkpoint import check_descriptor, load_checkpoint
    from rap_model.features import KeypointConfig, build_descriptor, extract_view_features
    from rap_model.registration import adaptive_voxel_size, register_keypoints
    from rap_model.sampling import SamplerConfig

    say = (lambda message: None) if args.no_progress else (lambda message: print(message, file=sys.stderr, flush=True))
    if len(args.clouds) < 2:
        raise ValueError("rap-register needs at least two clouds")
    for name, value, low in (("--steps", args.steps, 1), ("--generations", args.generations, 1)):
        if value < low:
            raise ValueError(f"{name} must be at least {low}, got {value}")
    reference = _reference(args.reference, len(args.clouds))
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
                          else "cpu")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device here")

    model = load_checkpoint(args.checkpoint).to(device)
    model.attention_backend = "auto"  # CUDA: torch varlen or flash-attn; CPU: the exact reference
    backend = resolve_backend("auto", torch.empty(1, 1, model.config.head_dim, device=device,
                                                  dtype=torch.bfloat16 if device.type == "cuda" else torch.float32))
    say(f"model {model.config.name} ({model.config.depth} layers, {model.config.descriptor_name} "
        f"{model.config.descriptor_dim}-d) from {args.checkpoint} [{model.checkpoint_info['format']}, "
        f"{model.checkpoint_info['weights']} weights] on {device} (attention: {backend})")

    name = args.descriptor or (model.config.descriptor_name if model.config.descriptor_name in ("fpfh", "minispinnet")
                               else "fpfh")
    options = {"weights": str(args.descriptor_weights)} if args.descriptor_weights is not None else {}
    descriptor = build_descriptor(name, **options)
    check_descriptor(model.config, descriptor.name, descriptor.dim)

    clouds, start = [], time.monotonic()
    for i, path in enumerate(args.clouds):
        clouds.append(read_cloud(path).points.astype(np.float64))
        say(f"read {i + 1}/{len(args.clouds)} {path.name}: {len(clouds[-1])} points")
    v_d = adaptive_voxel_size(clouds) if args.voxel_size is None else float(args.voxel_size)
    if not v_d > 0:
        raise ValueError(f"--voxel-size must be positive, got {args.voxel_size}")
    config = KeypointConfig(voxel_size=v_d, alpha_s=args.alpha_s)
    keypoints, features = [], []
    for i, points in enumerate(clouds):
        extracted = extract_view_features(points, config, descriptor, seed=args.seed)
        if len(extracted.keypoints) == 0:
            raise ValueError(f"{args.clouds[i]}: no keypoints left after voxelization ({v_d:g}) and outlier removal")
        keypoints.append(extracted.keypoints)
        features.append(extracted.features)
        say(f"features {i + 1}/{len(clouds)}: {len(extracted.keypoints)} keypoints ({descriptor.name}, v_d {v_d:g})")
    say(f"sampling: {sum(len(k) for k in keypoints)} tokens, {args.steps} steps x {args.generations} generations")
    sampler = SamplerConfig(steps=args.steps, rigidity_forcing=True, n_generations=args.generations)
    with torch.no_grad():
        result = register_keypoints(keypoints, features, model, sampler=sampler, seed=args.seed)
    poses = result.poses  # anchor-from-view
    ref = result.anchor_view if reference == "anchor" else reference
    poses = np.linalg.inv(poses[ref]) @ poses

    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, format_poses(poses, args.pose_format))
    say(f"wrote {args.out} ({len(poses)} poses, {args.pose_format}, frame of cloud {ref}; anchor cloud "
        f"{result.anchor_view}; rigidity RMSE {result.rigidity_rmse:.4g}) in {time.monotonic() - start:.1f} s")
    if args.png is not None:
        draw_registered(args.png, clouds, poses, [p.name for p in args.clouds])
        say(f"wrote {args.png}")
    return 0


def _reference(text: str, n: int) -> int | str:
    if text == "anchor":
        return "anchor"
    try:
        index = int(text)
    except ValueError:
        raise ValueError(f"--reference must be a cloud index or 'anchor', got {text!r}") from None
    if not 0 <= index < n:
        raise ValueError(f"--reference {index}: there are {n} clouds (0..{n - 1})")
    return index


def format_poses(poses: np.ndarray, pose_format: str) -> str:
    """Text of `poses` (N, 4, 4): KITTI rows, TUM lines (time = index) or 4x4 blocks."""
    poses = np.asarray(poses, dtype=np.float64)
    if pose_format == "kitti":
        return "".join(" ".join(f"{v:.12e}" for v in p[:3].reshape(-1)) + "\n" for p in poses)
    if pose_format == "tum":
        quaternions = matrix_to_quaternion(poses[:, :3, :3])
        return "# time x y z qx qy qz qw\n" + "".join(
            f"{i:.1f} " + " ".join(f"{v:.12f}" for v in (*p[:3, 3], *q)) + "\n"
            for i, (p, q) in enumerate(zip(poses, quaternions)))
    if pose_format == "4x4":
        return "\n".join("".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in p) for p in poses)
    raise ValueError(f"unknown pose format {pose_format!r}; choose one of {', '.join(POSE_FORMATS)}")


def draw_registered(path: Path, clouds: list[np.ndarray], poses: np.ndarray, names: list[str],
                    max_points: int = 40_000) -> None:
    """Top-down (x-y) and side (x-z) views of the clouds moved by `poses`, one colour per cloud."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    rng = np.random.default_rng(0)
    per_cloud = max(1, max_points // len(clouds))
    colours = colormaps["tab10" if len(clouds) <= 10 else "turbo"](np.linspace(0, 1, len(clouds)) if len(clouds) > 10
                                                                    else np.arange(len(clouds)))
    fig = Figure(figsize=(12, 6))
    top, side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for i, (points, pose) in enumerate(zip(clouds, poses)):
        if len(points) > per_cloud:
            points = points[rng.choice(len(points), per_cloud, replace=False)]
        moved = points @ pose[:3, :3].T + pose[:3, 3]
        label = names[i] if len(clouds) <= 12 else None
        top.scatter(moved[:, 0], moved[:, 1], s=0.3, color=colours[i], label=label, rasterized=True)
        side.scatter(moved[:, 0], moved[:, 2], s=0.3, color=colours[i], rasterized=True)
    for axes, title, ylabel in ((top, "top (x-y)", "y"), (side, "side (x-z)", "z")):
        axes.set_title(title)
        axes.set_xlabel("x")
        axes.set_ylabel(ylabel)
        axes.set_aspect("equal", adjustable="datalim")
    if len(clouds) <= 12:
        top.legend(markerscale=12, fontsize=8, loc="best")
    fig.suptitle(f"{len(clouds)} clouds registered by RAP, coloured per cloud")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as handle:
        fig.savefig(handle, format="png", dpi=110)


if __name__ == "__main__":
    sys.exit(main())
