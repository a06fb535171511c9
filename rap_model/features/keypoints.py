"""Keypoint selection (the paper's Algorithm 1, first half) and per-view feature extraction.

Voxel-downsample at v_d, remove statistical outliers, count the occupied coverage voxels V at v_c,
take K = floor(alpha_s * V) keypoints (clipped to [k_min, k_max]) by farthest point sampling, and
describe each keypoint on a ball patch of radius patch_radius_factor * v_d in the downsampled cloud.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .descriptors import Descriptor


@dataclass(frozen=True)
class KeypointConfig:
    voxel_size: float = 0.25  # v_d
    coverage_voxel: float | None = None  # v_c; None means 8 * v_d
    alpha_s: float = 0.2
    k_min: int = 32
    k_max: int = 5000
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    patch_radius_factor: float = 20.0

    @property
    def coverage(self) -> float:
        return self.coverage_voxel if self.coverage_voxel is not None else 8.0 * self.voxel_size

    @property
    def patch_radius(self) -> float:
        return self.patch_radius_factor * self.voxel_size

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ViewFeatures:
    keypoints: np.ndarray  # (K, 3) float32, in the view's own frame
    features: np.ndarray  # (K, D) float32
    downsampled: np.ndarray  # (P, 3) float32, the cloud after voxelization and outlier removal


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


def farthest_point_sampling(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of k points by FPS, starting from point 0 (deterministic)."""
    import fpsample

    if k >= len(points):
        return np.arange(len(points))
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    # The bucket kd-line variant is exact FPS with a kd-tree acceleration; h=7 is fpsample's advice
    # for clouds of 10^4-10^5 points.
    idx = fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(points, dtype=np.float32), k, h=7, start_idx=0)
    return np.asarray(idx, dtype=np.int64)


def select_keypoints(points: np.ndarray, cfg: KeypointConfig) -> tuple[np.ndarray, np.ndarray]:
    """(downsampled cloud, keypoints) of a view, both float32."""
    down = voxel_downsample(points, cfg.voxel_size)
    down = remove_outliers(down, cfg.outlier_neighbors, cfg.outlier_std_ratio)
    idx = farthest_point_sampling(down, keypoint_count(down, cfg))
    return down, down[idx]


def extract_view_features(points: np.ndarray, cfg: KeypointConfig, descriptor: Descriptor, seed: int = 0) -> ViewFeatures:
    """Keypoints and their descriptors for one view (points in the view's own frame)."""
    down, keypoints = select_keypoints(points, cfg)
    features = descriptor.compute(down, keypoints, cfg.patch_radius, seed=seed)
    if features.shape != (len(keypoints), descriptor.dim):
        raise RuntimeError(
            f"descriptor {descriptor.name!r} returned shape {features.shape}, expected {(len(keypoints), descriptor.dim)}"
        )
    return ViewFeatures(keypoints.astype(np.float32), features.astype(np.float32), down)
