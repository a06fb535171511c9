"""Keypoint selection (the paper's Algorithm 1, first half) and per-view feature extraction.

Voxel-downsample at v_d, remove statistical outliers, count the occupied coverage voxels V at v_c,
take K = floor(alpha_s * V) keypoints (clipped to [k_min, k_max]) by farthest point sampling, and
describe each keypoint on a ball patch of radius patch_radius_factor * v_d. The defaults are those of
RAP's public code (demo.py, dataset_process/extract_sample_features.py): v_c = 4 v_d, outlier std
ratio 2.5, FPS from a seeded random start, and the patches cut from the voxelized view before
outlier removal (the outliers are left out of the keypoints only).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from rap_model.seeding import rng as seeded_rng

from .descriptors import Descriptor

# The cloud the descriptor patches are cut from: "unfiltered" = voxelized (RAP's), "filtered" = after
# outlier removal as well (this project's first convention).
PatchContext = Literal["unfiltered", "filtered"]
# FPS's first point: "seeded" = drawn from the view's seed (RAP's random start), "first" = point 0.
FpsStart = Literal["seeded", "first"]


@dataclass(frozen=True)
class KeypointConfig:
    voxel_size: float = 0.25  # v_d
    coverage_voxel: float | None = None  # v_c; None means 4 * v_d (RAP's demo.py)
    alpha_s: float = 0.2
    k_min: int = 200  # RAP's demo.py bounds; curation sets its own per sample kind (curate.config)
    k_max: int = 20000
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.5
    patch_radius_factor: float = 20.0
    patch_context: PatchContext = "unfiltered"
    fps_start: FpsStart = "seeded"

    @property
    def coverage(self) -> float:
        return self.coverage_voxel if self.coverage_voxel is not None else 4.0 * self.voxel_size

    @property
    def patch_radius(self) -> float:
        return self.patch_radius_factor * self.voxel_size

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ViewFeatures:
    keypoints: np.ndarray  # (K, 3) float32, in the view's own frame
    features: np.ndarray  # (K, D) float32
    downsampled: np.ndarray  # (P, 3) float32, the cloud after voxelization and outlier removal (view frame)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroid of the points in each occupied voxel (open3d's voxel_down_sample)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(cloud.voxel_down_sample(voxel_size).points, dtype=np.float32)


def remove_outliers(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    import open3d as o3d

    if len(points) <= neighbors:
        return points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbors, std_ratio=std_ratio)
    return points[np.sort(np.asarray(kept, dtype=np.int64))]


def occupied_voxels(points: np.ndarray, voxel_size: float) -> int:
    keys = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    return len(np.unique(keys, axis=0)) if len(keys) else 0


def keypoint_count(downsampled: np.ndarray, cfg: KeypointConfig) -> int:
    k = int(np.floor(cfg.alpha_s * occupied_voxels(downsampled, cfg.coverage)))
    return int(min(max(k, cfg.k_min), cfg.k_max, len(downsampled)))


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices of k points by FPS, starting from point `start` (deterministic)."""
    import fpsample

    if k >= len(points):
        return np.arange(len(points))
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    if not 0 <= start < len(points):
        raise ValueError(f"FPS start {start} is outside the cloud of {len(points)} points")
    # Plain exact FPS (O(N k); 0.2 s for 750 of 40k points). fpsample 1.0.2's faster bucket variants
    # take start_idx as an index into their own kd-tree order, so they start from another point.
    idx = fpsample.fps_sampling(np.ascontiguousarray(points, dtype=np.float32), k, start_idx=int(start))
    return np.asarray(idx, dtype=np.int64)


def fps_start(n_points: int, cfg: KeypointConfig, seed: int) -> int:
    """FPS's first point for a view of n_points (> 0) points described with `seed`."""
    if cfg.fps_start == "first":
        return 0
    return int(seeded_rng(seed, "fps_start").integers(n_points))


def _select(points: np.ndarray, cfg: KeypointConfig, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(voxelized cloud, voxelized cloud without outliers, keypoints), all float32."""
    voxelized = voxel_downsample(points, cfg.voxel_size)
    down = remove_outliers(voxelized, cfg.outlier_neighbors, cfg.outlier_std_ratio)
    if len(down) == 0:
        return voxelized, down, down
    idx = farthest_point_sampling(down, keypoint_count(down, cfg), fps_start(len(down), cfg, seed))
    return voxelized, down, down[idx]


def select_keypoints(points: np.ndarray, cfg: KeypointConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(downsampled cloud without outliers, keypoints) of a view, both float32."""
    _, down, keypoints = _select(points, cfg, seed)
    return down, keypoints


def extract_view_features(
    points: np.ndarray, cfg: KeypointConfig, descriptor: Descriptor, seed: int = 0, rotation: np.ndarray | None = None
) -> ViewFeatures:
    """Keypoints and their descriptors for one view (points in the view's own frame).

    rotation: (3, 3) rotation into the frame the view is described in (curation: the view pose's
    rotation, so that z is the world's up, the cylinder axis of RAP's MiniSpinNet patches). The
    view is voxelized, sampled and described in that frame; the keypoints come back in the view's.
    """
    points = np.asarray(points, dtype=np.float32)
    if rotation is not None:
        rotation = np.asarray(rotation, dtype=np.float64)
        if rotation.shape != (3, 3):
            raise ValueError(f"view rotation must have shape (3, 3), got {rotation.shape}")
        points = (points.astype(np.float64) @ rotation.T).astype(np.float32)
    voxelized, down, keypoints = _select(points, cfg, seed)
    context = voxelized if cfg.patch_context == "unfiltered" else down
    features = descriptor.compute(context, keypoints, cfg.patch_radius, seed=seed)
    if features.shape != (len(keypoints), descriptor.dim):
        raise RuntimeError(
            f"descriptor {descriptor.name!r} returned shape {features.shape}, expected {(len(keypoints), descriptor.dim)}"
        )
    if rotation is not None:  # back to the view's frame (row vectors: p @ R undoes p @ R.T)
        keypoints = (keypoints.astype(np.float64) @ rotation).astype(np.float32)
        down = (down.astype(np.float64) @ rotation).astype(np.float32)
    return ViewFeatures(keypoints.astype(np.float32), features.astype(np.float32), down)
