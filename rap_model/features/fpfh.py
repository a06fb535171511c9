"""FPFH (33-d, open3d): the dependency-light default descriptor."""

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
        }

    def compute(self, points: np.ndarray, keypoints: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
        import open3d as o3d

        points = np.ascontiguousarray(points, dtype=np.float64)
        keypoints = np.ascontiguousarray(keypoints, dtype=np.float64)
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        # open3d computes FPFH for every point of a cloud; evaluating it on the keypoints with the
        # full cloud as the neighbourhood needs the keypoints in the same cloud. They are appended
        # (FPS keypoints are points of the cloud, so this only duplicates them) and read back.
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([points, keypoints])))
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=radius * self.normal_radius_factor, max_nn=self.normal_max_nn)
        )
        # Normals from PCA have an arbitrary sign; orient them towards the view's origin (the sensor
        # for a scan) so the descriptor does not flip between views of the same surface.
        cloud.orient_normals_towards_camera_location(np.zeros(3))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=self.max_nn)
        )
        features = np.asarray(fpfh.data, dtype=np.float32).T
        return np.ascontiguousarray(features[len(points):])
