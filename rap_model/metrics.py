"""Registration metrics as the RAP paper defines them (supplement, "Evaluation metrics").

- RE = arccos((tr(R_gt^T R_est) - 1) / 2) in degrees, TE = |t_gt - t_est|.
- Multi-view poses are defined up to one global transform, so edges compare relative poses: for a
  pair (i, j) the transform from view j into view i, inv(T_i) T_j, with T world-from-view.
- Edge success over valid (overlapping) pairs: RE below 15 degrees and TE, normalized by the longest
  axis of the bounding box of the ground-truth registered cloud, below 2.5 % (strict: 3 degrees,
  0.5 %). Graph success: every valid edge succeeds.
- Chamfer distance CD = sqrt((mean_p min_q |p - q|^2 + mean_q min_p |q - p|^2) / 2) between the
  registered and the ground-truth registered cloud; normalized global RMSE: the RMS distance between
  corresponding points of the two, divided by the same bounding-box axis.
For CD and RMSE the estimated cloud is first brought into the ground truth's frame by the rigid
transform that best aligns the two over the known correspondences (Kabsch over all points): the
global gauge of multi-view poses is arbitrary and this choice favours no view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from .geometry import invert_transform, kabsch_numpy, make_transform


@dataclass(frozen=True)
class SuccessThresholds:
    rotation_deg: float = 15.0
    translation_ratio: float = 0.025  # of the longest bounding-box axis of the GT registered cloud


DEFAULT_THRESHOLDS = SuccessThresholds()
STRICT_THRESHOLDS = SuccessThresholds(rotation_deg=3.0, translation_ratio=0.005)


def rotation_error_deg(r_gt: np.ndarray, r_est: np.ndarray) -> np.ndarray:
    """RE in degrees of rotations (..., 3, 3).

    Evaluated as atan2(sin, cos) of the angle of R_gt^T R_est, which equals the paper's
    arccos((tr - 1) / 2) but keeps its precision for small errors (arccos loses half the digits
    near 0: float32 round-off alone would read as ~0.01 degrees).
    """
    delta = np.swapaxes(np.asarray(r_gt, dtype=np.float64), -1, -2) @ np.asarray(r_est, dtype=np.float64)
    cos = (np.trace(delta, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack(
        [delta[..., 2, 1] - delta[..., 1, 2], delta[..., 0, 2] - delta[..., 2, 0], delta[..., 1, 0] - delta[..., 0, 1]],
        axis=-1,
    )  # 2 sin(angle) times the rotation axis
    sin = np.linalg.norm(axis, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def translation_error(t_gt: np.ndarray, t_est: np.ndarray) -> np.ndarray:
    """TE of translations (..., 3), in their unit."""
    return np.linalg.norm(np.asarray(t_gt, dtype=np.float64) - np.asarray(t_est, dtype=np.float64), axis=-1)


def relative_pose_errors(poses_gt: np.ndarray, poses_est: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(RE degrees (E,), TE (E,)) of the relative poses inv(T_i) T_j of edges (E, 2) = (i, j)."""
    poses_gt, poses_est = _check_poses(poses_gt, poses_est)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if edges.size and (edges.min() < 0 or edges.max() >= len(poses_gt)):
        raise ValueError(f"edges reference views outside 0..{len(poses_gt) - 1}")
    rel_gt = invert_transform(poses_gt[edges[:, 0]]) @ poses_gt[edges[:, 1]]
    rel_est = invert_transform(poses_est[edges[:, 0]]) @ poses_est[edges[:, 1]]
    return (
        rotation_error_deg(rel_gt[:, :3, :3], rel_est[:, :3, :3]),
        translation_error(rel_gt[:, :3, 3], rel_est[:, :3, 3]),
    )


def valid_edges(n_views: int, overlap: np.ndarray | None = None) -> np.ndarray:
    """Pairs (i < j) (E, 2) with non-zero overlap; every pair when `overlap` (N, N) is None."""
    i, j = np.triu_indices(n_views, k=1)
    if overlap is not None:
        overlap = np.asarray(overlap, dtype=np.float64)
        if overlap.shape != (n_views, n_views):
            raise ValueError(f"overlap must be ({n_views}, {n_views}), got {overlap.shape}")
        keep = (overlap[i, j] > 0) | (overlap[j, i] > 0)
        i, j = i[keep], j[keep]
    return np.stack([i, j], axis=1)


def scoring_overlap(overlap: np.ndarray) -> np.ndarray | None:
    """The overlap matrix (N, N) a registration of N views is scored by: `overlap`, or None (every pair
    an edge, as `valid_edges` reads None) when no pair of views overlaps. Views curated with zero
    overlap (a ModelNet pair of zero voxel IoU, which its preset allows) are still one registration
    problem, and validation and rap-eval score them on every pair alike."""
    overlap = np.asarray(overlap, dtype=np.float64)
    return overlap if len(valid_edges(len(overlap), overlap)) else None


def bbox_longest_axis(points: np.ndarray) -> float:
    """Longest edge of the axis-aligned bounding box of points (M, 3)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be a non-empty (M, 3) array, got shape {points.shape}")
    return float((points.max(axis=0) - points.min(axis=0)).max())


def registered_cloud(views: Sequence[np.ndarray], poses: np.ndarray) -> np.ndarray:
    """All views (M_i, 3), each mapped by its pose (N, 4, 4), concatenated (M, 3) float64."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(views) != len(poses):
        raise ValueError(f"{len(views)} views but {len(poses)} poses")
    return np.concatenate([np.asarray(v, dtype=np.float64) @ p[:3, :3].T + p[:3, 3] for v, p in zip(views, poses)])


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The paper's CD between point sets a (M, 3) and b (P, 3), exact nearest neighbours in float64."""
    a_t = torch.from_numpy(np.asarray(a, dtype=np.float64))
    b_t = torch.from_numpy(np.asarray(b, dtype=np.float64))
    if a_t.dim() != 2 or b_t.dim() != 2 or a_t.shape[1] != 3 or b_t.shape[1] != 3 or not len(a_t) or not len(b_t):
        raise ValueError(
            f"chamfer_distance needs two non-empty (M, 3) arrays, got {tuple(a_t.shape)} and {tuple(b_t.shape)}"
        )
    return float(np.sqrt(0.5 * (_mean_nearest_sq(a_t, b_t) + _mean_nearest_sq(b_t, a_t))))


def _mean_nearest_sq(query: torch.Tensor, reference: torch.Tensor) -> float:
    # Chunks keep the distance matrix near 2^24 entries (128 MiB in float64).
    chunk = max(1, (1 << 24) // len(reference))
    total = 0.0
    for start in range(0, len(query), chunk):
        d = torch.cdist(query[start:start + chunk], reference, compute_mode="donot_use_mm_for_euclid_dist")
        total += float(d.min(dim=1).values.square().sum())
    return total / len(query)


@dataclass
class MultiViewMetrics:
    """Metrics of one multi-view sample."""

    edges: np.ndarray  # (E, 2) valid pairs (i, j)
    rotation_error_deg: np.ndarray  # (E,) of inv(T_i) T_j
    translation_error: np.ndarray  # (E,) in the views' unit
    normalized_translation_error: np.ndarray  # (E,) TE / extent
    extent: float  # longest bounding-box axis of the GT registered cloud
    edge_success: float  # fraction of valid edges that succeed
    graph_success: bool  # every valid edge succeeds
    edge_success_strict: float
    graph_success_strict: bool
    chamfer_distance: float  # in the views' unit, after global alignment
    normalized_global_rmse: float  # RMSE over corresponding points / extent, after global alignment


def evaluate_multiview(
    views: Sequence[np.ndarray],
    poses_gt: np.ndarray,
    poses_est: np.ndarray,
    overlap: np.ndarray | None = None,
    thresholds: SuccessThresholds = DEFAULT_THRESHOLDS,
    strict: SuccessThresholds = STRICT_THRESHOLDS,
) -> MultiViewMetrics:
    """All metrics of a sample: views (M_i, 3) in their own frames (keypoints or dense clouds),
    poses (N, 4, 4) world-from-view (the estimate in any global frame), overlap (N, N) or None."""
    poses_gt, poses_est = _check_poses(poses_gt, poses_est)
    edges = valid_edges(len(poses_gt), overlap)
    if len(edges) == 0:
        raise ValueError("evaluate_multiview: the sample has no valid (overlapping) view pair")
    gt_cloud = registered_cloud(views, poses_gt)
    extent = bbox_longest_axis(gt_cloud)
    if not extent > 0:
        raise ValueError("evaluate_multiview: the ground-truth registered cloud has zero extent")

    re, te = relative_pose_errors(poses_gt, poses_est, edges)
    te_norm = te / extent
    ok = (re < thresholds.rotation_deg) & (te_norm < thresholds.translation_ratio)
    ok_strict = (re < strict.rotation_deg) & (te_norm < strict.translation_ratio)

    aligned = registered_cloud(views, align_poses(poses_est, views, poses_gt))
    rmse = float(np.sqrt(np.mean(np.sum((aligned - gt_cloud) ** 2, axis=1))))
    return MultiViewMetrics(
        edges=edges,
        rotation_error_deg=re,
        translation_error=te,
        normalized_translation_error=te_norm,
        extent=extent,
        edge_success=float(ok.mean()),
        graph_success=bool(ok.all()),
        edge_success_strict=float(ok_strict.mean()),
        graph_success_strict=bool(ok_strict.all()),
        chamfer_distance=chamfer_distance(aligned, gt_cloud),
        normalized_global_rmse=rmse / extent,
    )


def align_poses(poses_est: np.ndarray, views: Sequence[np.ndarray], poses_gt: np.ndarray) -> np.ndarray:
    """The estimated poses moved by the one rigid transform that best aligns their registered cloud
    onto the ground truth's (the gauge `evaluate_multiview` uses for CD and RMSE)."""
    poses_gt, poses_est = _check_poses(poses_gt, poses_est)
    rotation, translation = kabsch_numpy(registered_cloud(views, poses_est), registered_cloud(views, poses_gt))
    return make_transform(rotation, translation) @ poses_est


def _check_poses(poses_gt: np.ndarray, poses_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses_gt = np.asarray(poses_gt, dtype=np.float64)
    poses_est = np.asarray(poses_est, dtype=np.float64)
    if poses_gt.ndim != 3 or poses_gt.shape[1:] != (4, 4) or poses_est.shape != poses_gt.shape:
        raise ValueError(f"poses must both be (N, 4, 4), got {poses_gt.shape} (gt) and {poses_est.shape} (estimate)")
    if not (np.isfinite(poses_gt).all() and np.isfinite(poses_est).all()):
        raise ValueError("poses contain NaN or infinite values")
    return poses_gt, poses_est
