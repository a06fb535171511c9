"""Canonicalization of one multi-view sample, and packing of samples into model batches.

The reference convention (DESIGN.md, and the public RAP data code), in each view's own frame:

- anchor = the view with the most keypoints (the lowest index on ties);
- every view i is centred on its own centroid c_i and rotated by R_i: R_i = I at inference; in
  training a random rotation (yaw uniform, roll and pitch within +-10 degrees, or uniform SO(3));
- scale s = 1.5 * max |coordinate| of the centred, rotated anchor (training: times U(0.9, 1.1));
- condition of view i: cond_i = R_i (q - c_i) / s, a similarity T_i_bar = (1/s, R_i, -R_i c_i / s);
- target (when ground-truth poses are given): the registered keypoints expressed in the anchor's own
  frame, centred on the anchor centroid, rotated by the anchor's R_a, divided by s, then re-centred
  on the centroid of all target points. The anchor's condition therefore equals its target up to a
  translation, which is what the anchor embedding tells the model.

The public code applies the training rotations to world-frame coordinates; here they apply to the
anchor's own frame. Inference only ever sees views in their own frames, so with this choice the
inference input (R = I) is exactly a training input with a zero rotation, whatever the dataset's
world frame is. Both agree whenever the world frame is the anchor's frame.

Lifting: a prediction x_i = R_hat_i cond_i + t_hat_i maps view i into the canonical frame by the
similarity M_i = [R_hat_i, t_hat_i] T_i_bar; the metric pose of view i in the anchor's frame is
M_a^-1 M_i, which is rigid (the scales cancel) and independent of the unknown canonical centring.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence, get_args

import numpy as np
import torch

from .config_io import check, check_choices
from .geometry import invert_transform, make_transform, rotation_from_euler, uniform_rotation

Rotation = Literal["yaw_tilt", "so3", "none"]
ROTATIONS: tuple[str, ...] = get_args(Rotation)


@dataclass(frozen=True)
class CanonicalConfig:
    """Canonicalization constants; the last three apply in training only."""

    scale_margin: float = 1.5  # s = scale_margin * max |coordinate| of the centred anchor
    rotation: Rotation = "yaw_tilt"  # "so3": uniform
    max_tilt_deg: float = 10.0  # roll and pitch bound for "yaw_tilt"
    scale_jitter: tuple[float, float] = (0.9, 1.1)  # s is multiplied by U(lo, hi)

    def __post_init__(self):  # a ConfigError (a ValueError) naming the field
        check_choices(self)
        check(self.scale_margin > 0, "scale_margin", f"must be positive, got {self.scale_margin}")
        lo, hi = self.scale_jitter
        check(0 < lo <= hi, "scale_jitter", f"must satisfy 0 < lo <= hi, got {self.scale_jitter}")
        check(0 <= self.max_tilt_deg <= 90, "max_tilt_deg", f"must be in [0, 90], got {self.max_tilt_deg}")


@dataclass
class CanonicalSample:
    """One sample in the canonical frame; the K tokens are the views' keypoints in view order."""

    cond: np.ndarray  # (K, 3) float32, each view centred, rotated, divided by scale
    features: np.ndarray  # (K, D) float32
    x0: np.ndarray | None  # (K, 3) float32 registered target, or None without ground truth
    scale: float  # s: canonical unit in the views' metric unit
    anchor: np.ndarray  # (K,) bool, tokens of the anchor view
    view_sizes: np.ndarray  # (N,) int64
    anchor_view: int
    canonical_from_view: np.ndarray  # (N, 4, 4) float64 similarities: cond_i = T_i_bar(view-frame point)

    @property
    def n_views(self) -> int:
        return len(self.view_sizes)

    @property
    def n_tokens(self) -> int:
        return len(self.cond)

    @property
    def view_offsets(self) -> np.ndarray:
        """(N+1,) token offset of each view."""
        return np.concatenate([[0], np.cumsum(self.view_sizes)])


def canonicalize(
    keypoints: Sequence[np.ndarray],
    features: Sequence[np.ndarray],
    poses: np.ndarray | None = None,
    *,
    train: bool = False,
    config: CanonicalConfig = CanonicalConfig(),
    rng: np.random.Generator | int | None = None,
) -> CanonicalSample:
    """Canonicalize one sample: per-view keypoints (K_i, 3) in the view's own frame, features (K_i, D).

    poses (N, 4, 4) world-from-view ground truth gives the target x0; without it x0 is None.
    train=True draws the rotations and scale jitter from `rng` (a Generator or a seed); train=False
    is deterministic and needs no rng.
    """
    points, descriptors = _check_views(keypoints, features)
    n_views = len(points)
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (n_views, 4, 4) or not np.isfinite(poses).all():
            raise ValueError(f"poses must be finite ({n_views}, 4, 4) world-from-view transforms, got shape {poses.shape}")
    if train:
        if rng is None:
            raise ValueError("canonicalize(train=True) needs rng (a numpy Generator or a seed)")
        rng = np.random.default_rng(rng)

    sizes = np.array([len(p) for p in points], dtype=np.int64)
    anchor_view = int(np.argmax(sizes))
    # Draw in a fixed order (all rotations, then the scale jitter) so a seed fixes the whole sample.
    rotations = [_training_rotation(config, rng) if train else np.eye(3) for _ in range(n_views)]
    centroids = [p.mean(axis=0) for p in points]

    anchor_centred = (points[anchor_view] - centroids[anchor_view]) @ rotations[anchor_view].T
    extent = float(np.abs(anchor_centred).max())
    if not extent > 0:
        raise ValueError(f"anchor view {anchor_view} has zero extent (all its keypoints coincide); cannot set the scale")
    scale = config.scale_margin * extent
    if train:
        scale *= float(rng.uniform(*config.scale_jitter))

    canonical_from_view = np.stack(
        [make_transform(r, -(r @ c) / scale, 1.0 / scale) for r, c in zip(rotations, centroids)]
    )
    cond = np.concatenate([(p - c) @ r.T / scale for p, c, r in zip(points, centroids, rotations)])

    x0 = None
    if poses is not None:
        anchor_from_view = invert_transform(poses[anchor_view]) @ poses
        registered = np.concatenate([p @ t[:3, :3].T + t[:3, 3] for p, t in zip(points, anchor_from_view)])
        target = (registered - centroids[anchor_view]) @ rotations[anchor_view].T / scale
        x0 = (target - target.mean(axis=0)).astype(np.float32)

    return CanonicalSample(
        cond=cond.astype(np.float32),
        features=np.concatenate(descriptors).astype(np.float32),
        x0=x0,
        scale=scale,
        anchor=np.repeat(np.arange(n_views) == anchor_view, sizes),
        view_sizes=sizes,
        anchor_view=anchor_view,
        canonical_from_view=canonical_from_view,
    )


def lift_poses(sample: CanonicalSample, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Metric anchor-from-view poses (N, 4, 4) float64 from per-view canonical rigid transforms.

    rotations (N, 3, 3), translations (N, 3) map each view's condition points onto its part of the
    canonical prediction (the sampler's output). The anchor view's pose is the identity.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    if rotations.shape != (sample.n_views, 3, 3) or translations.shape != (sample.n_views, 3):
        raise ValueError(
            f"lift_poses: expected rotations ({sample.n_views}, 3, 3) and translations ({sample.n_views}, 3), "
            f"got {rotations.shape} and {translations.shape}"
        )
    predicted = np.stack([make_transform(r, t) for r, t in zip(rotations, translations)]) @ sample.canonical_from_view
    poses = invert_transform(predicted[sample.anchor_view]) @ predicted
    poses[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return poses


def _check_views(
    keypoints: Sequence[np.ndarray], features: Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if len(keypoints) == 0:
        raise ValueError("canonicalize: no views")
    if len(features) != len(keypoints):
        raise ValueError(f"canonicalize: {len(keypoints)} keypoint arrays but {len(features)} feature arrays")
    points, descriptors = [], []
    for i, (p, f) in enumerate(zip(keypoints, features)):
        p = np.asarray(p, dtype=np.float64)
        f = np.asarray(f)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"view {i}: keypoints must be a non-empty (K, 3) array, got shape {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"view {i}: keypoints contain NaN or infinite values")
        if f.ndim != 2 or len(f) != len(p):
            raise ValueError(f"view {i}: features must be ({len(p)}, D), got shape {f.shape}")
        if f.shape[1] != np.shape(features[0])[1]:
            raise ValueError(f"view {i}: feature dim {f.shape[1]} differs from view 0's {np.shape(features[0])[1]}")
        points.append(p)
        descriptors.append(f)
    return points, descriptors


def _training_rotation(config: CanonicalConfig, rng: np.random.Generator) -> np.ndarray:
    if config.rotation == "so3":
        return uniform_rotation(rng)
    if config.rotation == "none":
        return np.eye(3)
    tilt = np.deg2rad(config.max_tilt_deg)
    yaw, pitch, roll = rng.uniform(0.0, 2 * np.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)
    return rotation_from_euler(yaw, pitch, roll)


# --------------------------------------------------------------------------------------------------
# Packing


@dataclass
class PackedBatch:
    """Canonical samples packed along the token axis (no padding), as the model takes them."""

    cond: torch.Tensor  # (T, 3) float32
    features: torch.Tensor  # (T, D) float32
    x0: torch.Tensor | None  # (T, 3) float32 targets, or None
    scales: torch.Tensor  # (B,) float32
    anchor: torch.Tensor  # (T,) bool
    cu_views: torch.Tensor  # (V+1,) int32 token offsets of the views
    cu_samples: torch.Tensor  # (B+1,) int32 token offsets of the samples
    cu_sample_views: torch.Tensor  # (B+1,) int64 view offsets of the samples

    @property
    def n_samples(self) -> int:
        return self.cu_samples.numel() - 1

    @property
    def n_views(self) -> int:
        return self.cu_views.numel() - 1

    @property
    def n_tokens(self) -> int:
        return self.cond.shape[0]

    @property
    def device(self) -> torch.device:
        return self.cond.device

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "PackedBatch":
        def move(tensor):
            return None if tensor is None else tensor.to(device, non_blocking=non_blocking)

        return PackedBatch(**{name: move(value) for name, value in vars(self).items()})

    def pin_memory(self) -> "PackedBatch":
        return PackedBatch(**{name: None if value is None else value.pin_memory() for name, value in vars(self).items()})


def pack_samples(samples: Sequence[CanonicalSample]) -> PackedBatch:
    """Pack canonical samples into one batch; x0 is packed when every sample has it."""
    if len(samples) == 0:
        raise ValueError("pack_samples: no samples")
    dims = {s.features.shape[1] for s in samples}
    if len(dims) > 1:
        raise ValueError(f"pack_samples: samples have different feature dims {sorted(dims)}")
    with_target = [s.x0 is not None for s in samples]
    if any(with_target) and not all(with_target):
        missing = [i for i, has_target in enumerate(with_target) if not has_target]
        raise ValueError(f"pack_samples: samples {missing} have no target x0 while others do")

    view_sizes = np.concatenate([s.view_sizes for s in samples])
    sample_sizes = np.array([s.n_tokens for s in samples])
    return PackedBatch(
        cond=torch.from_numpy(np.concatenate([s.cond for s in samples])),
        features=torch.from_numpy(np.concatenate([s.features for s in samples])),
        x0=torch.from_numpy(np.concatenate([s.x0 for s in samples])) if all(with_target) else None,
        scales=torch.tensor([s.scale for s in samples], dtype=torch.float32),
        anchor=torch.from_numpy(np.concatenate([s.anchor for s in samples])),
        cu_views=_offsets(view_sizes, torch.int32),
        cu_samples=_offsets(sample_sizes, torch.int32),
        cu_sample_views=_offsets(np.array([s.n_views for s in samples]), torch.int64),
    )


def _offsets(sizes: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(np.concatenate([[0], np.cumsum(sizes)])).to(dtype)
