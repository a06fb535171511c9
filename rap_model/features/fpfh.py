"""FPFH (33-d, open3d): the dependency-light default descriptor.

Computed only at the keypoints (open3d's `indices=`), with normals estimated on the view's cloud:
the values are those of open3d's FPFH over the whole cloud, read at the keypoints, at the cost of
the keypoints' neighbourhoods instead of the whole cloud.
"""

from __future__ import annotations

import numpy as np


class FPFHDescriptor:
    name = "fpfh"
    dim = 33

    def __init__(self, max_nn: int = 100, normal_radius_factor: float = 0.5, normal_max_nn: int = 30):
        # Normals come from a smaller ball than the histogram (half the patch radius by default):
        # a 20 * v_d ball for normals would smooth away the local geometry FPFH describes.
        self.max_nn = int(max_nn)
        self.normal_radius_factor = float(normal_radius_factor)
        self.normal_max_nn = int(normal_max_nn)

    def identity(self) -> dict:
        return {
            "name": self.name,
            "dim": self.dim,
            "max_nn": self.max_nn,
            "normal_radius_factor": self.normal_radius_factor,
            "normal_max_nn": self.normal_max_nn,
            # Values at the keypoints of the cloud itself; earlier data appended the keypoints to the
            # cloud (duplicated points in every neighbourhood), which is a different descriptor.
            "evaluation": "cloud_indices",
        }

    def compute(self, points: np.ndarray, keypoints: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
        import open3d as o3d

        points = np.ascontiguousarray(points, dtype=np.float64)
        keypoints = np.ascontiguousarray(keypoints, dtype=np.float64)
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        # Keypoints that are points of the cloud (FPS keypoints always are) are evaluated at their
        # index; any other keypoint is added to the cloud, so that it has an index too.
        indices, extra = _indices_in(points, keypoints)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([points, extra]) if len(extra) else points))
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=radius * self.normal_radius_factor, max_nn=self.normal_max_nn)
        )
        # Normals from PCA have an arbitrary sign; orient them towards the view's origin (the sensor
        # for a scan) so the descriptor does not flip between views of the same surface.
        cloud.orient_normals_towards_camera_location(np.zeros(3))
        # open3d 0.20 returns one row per distinct index in ascending index order, whatever the order
        # asked: ask for the sorted distinct indices and map the rows back to the keypoints.
        distinct, row_of_keypoint = np.unique(indices, return_inverse=True)
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=self.max_nn), distinct.tolist()
        )
        features = np.asarray(fpfh.data, dtype=np.float32).T
        if len(features) != len(distinct):
            raise RuntimeError(f"fpfh: open3d returned {len(features)} rows for {len(distinct)} keypoints")
        return np.ascontiguousarray(features[row_of_keypoint.reshape(-1)])


def _indices_in(points: np.ndarray, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index in the cloud of each keypoint, the keypoints that are not points of the cloud): the
    unmatched ones get the indices len(points), len(points) + 1, ... in their order."""
    from scipy.spatial import cKDTree

    if len(points):
        distance, nearest = cKDTree(points).query(keypoints, k=1)
        found = distance == 0.0
    else:
        nearest, found = np.zeros(len(keypoints), np.int64), np.zeros(len(keypoints), bool)
    indices = np.asarray(nearest, dtype=np.int64).copy()
    indices[~found] = len(points) + np.arange(int((~found).sum()))
    return indices, keypoints[~found]
