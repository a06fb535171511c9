"""The end-user call: register raw point clouds of any size with a RAP model.

Pipeline (the paper's Sec. 3.4): keypoints and descriptors per view (`rap_model.features`, the same
code curation uses) -> canonicalization (inference mode) -> rigidity-forcing flow sampling -> lift
the per-view canonical transforms to metric poses of the dense views.

The poses map each view's own frame into the frame of the anchor view (the view with the most
keypoints), whose pose is therefore the identity: multi-view registration fixes poses only up to
one global transform, and the anchor's frame is the one the model generates in. To express them in
the frame of view j instead: `np.linalg.inv(poses[j]) @ poses`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from .canonical import CanonicalSample, canonicalize, lift_poses, pack_samples
from .checkpoint import check_descriptor, load_checkpoint
from .features import Descriptor, KeypointConfig, build_descriptor, extract_view_features
from .sampling import SamplerConfig, sample_flow


@dataclass
class Registration:
    """Result of registering one set of keypoint views."""

    poses: np.ndarray  # (N, 4, 4) float64 anchor-from-view, metric
    anchor_view: int
    rigidity_rmse: float  # selection criterion of the kept generation, in the views' metric unit
    sample: CanonicalSample  # the model's input


def register(
    views: Sequence[np.ndarray],
    features: Sequence[np.ndarray] | None = None,
    *,
    model=None,
    descriptor: str | Descriptor = "fpfh",
    voxel_size: float | None = None,
    alpha_s: float = 0.2,
    steps: int = 10,
    n_generations: int = 1,
    rigidity_forcing: bool = True,
    seed: int = 0,
    device: str | torch.device | None = None,
) -> np.ndarray:
    """Register N >= 2 point clouds (M_i, 3), each in its own frame: poses (N, 4, 4) anchor-from-view.

    model: a `RAPModel` or the path of a checkpoint (`rap_model.checkpoint.load_checkpoint`).
    features: None to extract keypoints and descriptors with `descriptor` (a name for
      `build_descriptor` or a Descriptor) at voxel size `voxel_size` (v_d; None: chosen from the
      scene size by `adaptive_voxel_size`) and sampling density `alpha_s`; or per-view descriptors
      (K_i, D), in which case `views` are taken as the keypoints themselves.
    steps, rigidity_forcing, n_generations: the sampler (`SamplerConfig`); seed fixes the features'
      randomness and the sampler's noise.
    device: where the model runs; None keeps a given model where it is, and puts a loaded one on
      CUDA when available. A given model is moved there (in place) and run in eval mode.
    """
    views = _check_clouds(views)
    net = _resolve_model(model, device)
    if features is None:
        if isinstance(descriptor, str):
            descriptor = build_descriptor(descriptor)
        _check_descriptor(net, descriptor.dim, descriptor.name)
        v_d = adaptive_voxel_size(views) if voxel_size is None else float(voxel_size)
        if not v_d > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        config = KeypointConfig(voxel_size=v_d, alpha_s=alpha_s)
        extracted = [extract_view_features(v, config, descriptor, seed=seed) for v in views]
        keypoints = [e.keypoints for e in extracted]
        features = [e.features for e in extracted]
        for i, k in enumerate(keypoints):
            if len(k) == 0:
                raise ValueError(f"view {i}: no keypoints left after voxelization and outlier removal")
    else:
        keypoints = views
    sampler = SamplerConfig(steps=steps, rigidity_forcing=rigidity_forcing, n_generations=n_generations)
    return register_keypoints(keypoints, features, net, sampler=sampler, seed=seed).poses


def register_keypoints(
    keypoints: Sequence[np.ndarray],
    features: Sequence[np.ndarray],
    model: torch.nn.Module,
    *,
    sampler: SamplerConfig = SamplerConfig(),
    seed: int = 0,
) -> Registration:
    """Register keypoint views (K_i, 3) with their descriptors (K_i, D) using `model` where it is."""
    sample = canonicalize(keypoints, features)
    _check_descriptor(model, sample.features.shape[1], None)
    device = next(model.parameters()).device
    batch = pack_samples([sample]).to(device)
    generator = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    try:
        result = sample_flow(model, batch, sampler, generator)
    finally:
        model.train(was_training)
    poses = lift_poses(sample, result.rotations.double().cpu().numpy(), result.translations.double().cpu().numpy())
    return Registration(
        poses=poses,
        anchor_view=sample.anchor_view,
        rigidity_rmse=float(result.rigidity_rmse[0]) * sample.scale,
        sample=sample,
    )


def adaptive_voxel_size(views: Sequence[np.ndarray]) -> float:
    """v_d from the scene size, the rule of the public RAP demo: the median over x, y, z of the
    per-axis median bounding-box extent of the views, divided by 200 (below 5 units: objects, rooms),
    400 (< 30), 600 (< 100), 800 (< 250), 1000 (< 500) or 1200, clipped to [1e-4, 0.4]."""
    extents = np.array([np.ptp(np.asarray(v, dtype=np.float64), axis=0) for v in views])
    size = float(np.median(np.median(extents, axis=0)))
    bands = ((5.0, 200.0), (30.0, 400.0), (100.0, 600.0), (250.0, 800.0), (500.0, 1000.0))
    divisor = next((d for bound, d in bands if size < bound), 1200.0)
    return float(np.clip(size / divisor, 1e-4, 0.4))


def _resolve_model(model, device) -> torch.nn.Module:
    if model is None:
        raise ValueError("register() needs model=: a RAPModel or the path of a checkpoint")
    if isinstance(model, (str, os.PathLike)):
        net = load_checkpoint(model)
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return net.to(device)
    if not isinstance(model, torch.nn.Module):
        raise ValueError(f"model must be a RAPModel or a checkpoint path, got {type(model).__name__}")
    return model if device is None else model.to(device)


def _check_descriptor(model: torch.nn.Module, dim: int, name: str | None) -> None:
    config = getattr(model, "config", None)
    if config is None:
        raise ValueError(f"model {type(model).__name__} has no .config; register() needs a RAPModel")
    if name is not None:
        check_descriptor(config, name, dim)
    elif dim != config.descriptor_dim and not config.keypoints_only:
        raise ValueError(
            f"model {config.name!r} was trained on {config.descriptor_dim}-d descriptors "
            f"({config.descriptor_name!r}) but the given features are {dim}-d"
        )


def _check_clouds(views: Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(views, np.ndarray) or len(views) < 2:
        raise ValueError("register() needs a list of at least 2 point clouds (M_i, 3)")
    clouds = []
    for i, v in enumerate(views):
        v = np.asarray(v, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"view {i}: expected a non-empty (M, 3) point array, got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"view {i}: points contain NaN or infinite values")
        clouds.append(v)
    return clouds
