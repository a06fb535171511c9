"""Rigid and similarity transforms, and the weighted Kabsch fit shared by the sampler and the metrics.

Conventions used everywhere in `rap_model`:
- points are rows, (..., N, 3); a transform (R, t) maps p -> R p + t, i.e. `points @ R.T + t`;
- 4x4 matrices are homogeneous, [[s R, t], [0, 0, 0, 1]] with a uniform scale s > 0 (s = 1: rigid),
  float64 numpy (poses, canonicalization frames); the per-step work of the sampler stays in torch;
- packed tokens (no padding) are split into segments by cumulative offsets [0, n0, n0 + n1, ..., T].
"""

from __future__ import annotations

import numpy as np
import torch

# A covariance whose norm is below this fraction of the product of the two point spreads carries no
# usable orientation (all points coincide, or numerical noise): the fit returns the identity rotation.
_DEGENERATE_COVARIANCE = 1e-9


# --------------------------------------------------------------------------------------------------
# Packed segments


def segment_ids(offsets: torch.Tensor, n_items: int | None = None) -> torch.Tensor:
    """Segment index (T,) int64 of every packed item, from offsets (S+1,)."""
    offsets = offsets.to(torch.int64)
    lengths = torch.diff(offsets)
    return torch.repeat_interleave(torch.arange(len(lengths), device=offsets.device), lengths, output_size=n_items)


def segment_sum(values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Per-segment sum (S, ...) of packed values (T, ...)."""
    ids = segment_ids(offsets, values.shape[0])
    out = values.new_zeros((len(offsets) - 1, *values.shape[1:]))
    return out.index_add_(0, ids, values)


def segment_mean(values: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Per-segment mean (S, ...) of packed values (T, ...); an empty segment gives 0."""
    counts = torch.diff(offsets.to(torch.int64)).to(values.dtype).clamp_min(1)
    return segment_sum(values, offsets) / counts.view(-1, *([1] * (values.dim() - 1)))


# --------------------------------------------------------------------------------------------------
# Kabsch


def segment_kabsch(
    source: torch.Tensor,
    target: torch.Tensor,
    offsets: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Best rigid transform per segment: (R (S,3,3), t (S,3)) minimizing sum w |R p + t - q|^2.

    source, target (T, 3) packed points with segment offsets (S+1,); weights (T,) >= 0 or None.
    Reflection-safe (det R = +1). Degenerate segments never give NaN: with no weight or all points
    coincident the rotation is the identity (and t moves the source centroid onto the target
    centroid); collinear points give some rotation that aligns the line. Computed in float64 and
    returned in the dtype of `source`. Not meant for back-propagation (SVD gradients are unstable
    at the degenerate cases this function accepts).
    """
    if source.shape != target.shape or source.dim() != 2 or source.shape[-1] != 3:
        raise ValueError(
            f"kabsch: source and target must both be (T, 3), got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    if offsets.dim() != 1 or offsets.numel() < 1:
        raise ValueError(f"kabsch: offsets must be a 1-d tensor [0, ..., T], got shape {tuple(offsets.shape)}")
    out_dtype = source.dtype
    p = source.to(torch.float64)
    q = target.to(torch.float64)
    if weights is None:
        w = torch.ones(p.shape[0], dtype=torch.float64, device=p.device)
    else:
        if weights.shape != (p.shape[0],):
            raise ValueError(f"kabsch: weights must be ({p.shape[0]},), got {tuple(weights.shape)}")
        w = weights.to(torch.float64)
        if bool((w < 0).any()):
            raise ValueError("kabsch: weights must be non-negative")

    total = segment_sum(w, offsets)
    safe_total = total.clamp_min(torch.finfo(torch.float64).tiny)[:, None]
    ids = segment_ids(offsets, p.shape[0])
    centroid_p = segment_sum(w[:, None] * p, offsets) / safe_total
    centroid_q = segment_sum(w[:, None] * q, offsets) / safe_total
    dp = p - centroid_p[ids]
    dq = q - centroid_q[ids]
    covariance = segment_sum(w[:, None, None] * dp[:, :, None] * dq[:, None, :], offsets)
    spread_p = segment_sum(w * dp.square().sum(-1), offsets).sqrt()
    spread_q = segment_sum(w * dq.square().sum(-1), offsets).sqrt()

    rotation = _rotation_from_covariance(covariance, spread_p * spread_q)
    translation = centroid_q - (rotation @ centroid_p[:, :, None])[:, :, 0]
    return rotation.to(out_dtype), translation.to(out_dtype)


def kabsch(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched best rigid transform: source, target (..., N, 3), weights (..., N) -> R (..., 3, 3), t (..., 3).

    Same fit and guarantees as `segment_kabsch`, for equally sized point sets.
    """
    if source.shape != target.shape or source.dim() < 2 or source.shape[-1] != 3:
        raise ValueError(
            f"kabsch: source and target must both be (..., N, 3), got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    batch_shape, n = source.shape[:-2], source.shape[-2]
    n_sets = int(np.prod(batch_shape, dtype=np.int64))
    offsets = torch.arange(n_sets + 1, device=source.device, dtype=torch.int64) * n
    flat_w = None
    if weights is not None:
        if weights.shape != source.shape[:-1]:
            raise ValueError(f"kabsch: weights must be {tuple(source.shape[:-1])}, got {tuple(weights.shape)}")
        flat_w = weights.reshape(-1)
    rotation, translation = segment_kabsch(source.reshape(-1, 3), target.reshape(-1, 3), offsets, flat_w)
    return rotation.reshape(*batch_shape, 3, 3), translation.reshape(*batch_shape, 3)


def kabsch_numpy(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`kabsch` for numpy arrays, in float64: (..., N, 3) -> R (..., 3, 3), t (..., 3)."""
    w = None if weights is None else torch.from_numpy(np.asarray(weights, dtype=np.float64))
    rotation, translation = kabsch(
        torch.from_numpy(np.asarray(source, dtype=np.float64)), torch.from_numpy(np.asarray(target, dtype=np.float64)), w
    )
    return rotation.numpy(), translation.numpy()


def _rotation_from_covariance(covariance: torch.Tensor, spread: torch.Tensor) -> torch.Tensor:
    """Proper rotation R maximizing tr(R H) for covariances H = sum w dp dq^T (S, 3, 3)."""
    u, _, vh = torch.linalg.svd(covariance)
    v = vh.transpose(-1, -2)
    # Flip the axis of the smallest singular value when the best orthogonal fit is a reflection.
    sign = torch.sign(torch.linalg.det(v @ u.transpose(-1, -2)))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    correction = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], dim=-1))
    rotation = v @ correction @ u.transpose(-1, -2)
    degenerate = torch.linalg.matrix_norm(covariance) <= _DEGENERATE_COVARIANCE * spread
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device).expand_as(rotation)
    return torch.where(degenerate[:, None, None], eye, rotation)


def apply_segment_transforms(
    points: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, offsets: torch.Tensor
) -> torch.Tensor:
    """Apply the transform of each segment (S,3,3), (S,3) to its packed points (T,3)."""
    ids = segment_ids(offsets, points.shape[0])
    return (rotations[ids] @ points[:, :, None])[:, :, 0] + translations[ids]


# --------------------------------------------------------------------------------------------------
# 4x4 transforms (numpy, float64)


def make_transform(rotation: np.ndarray, translation: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Homogeneous 4x4 of p -> scale * R p + t."""
    if not scale > 0:
        raise ValueError(f"transform scale must be positive, got {scale}")
    transform = np.eye(4)
    transform[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    transform[:3, 3] = np.asarray(translation, dtype=np.float64)
    return transform


def transform_scale(transform: np.ndarray) -> np.ndarray:
    """Uniform scale of similarity transforms (..., 4, 4) -> (...)."""
    return np.cbrt(np.linalg.det(np.asarray(transform, dtype=np.float64)[..., :3, :3]))


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid or similarity transforms (..., 4, 4), without a general matrix inverse."""
    transform = np.asarray(transform, dtype=np.float64)
    scale = transform_scale(transform)[..., None, None]
    inv_linear = np.swapaxes(transform[..., :3, :3], -1, -2) / scale**2  # (s R)^-1 = R^T / s
    inverse = np.zeros_like(transform)
    inverse[..., :3, :3] = inv_linear
    inverse[..., :3, 3] = -(inv_linear @ transform[..., :3, 3:4])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) mapped by a 4x4 transform, float64."""
    transform = np.asarray(transform, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


# --------------------------------------------------------------------------------------------------
# Rotations


def rotation_from_euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians (z is up)."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cy, sy = np.cos(pitch), np.sin(pitch)
    cx, sx = np.cos(roll), np.sin(roll)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ ry @ rx


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (normalized Gaussian quaternion)."""
    w, x, y, z = rng.standard_normal(4)
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
