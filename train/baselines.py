"""Reference registrations scored in the same harness as the model (`train.evaluate`).

- identity: every view's pose is the identity (the views left where they are): what a model that
  learned nothing would score, the floor of every table.
- fpfh-ransac: the classical pipeline, per view pair: voxel downsampling, FPFH (open3d), RANSAC over
  feature matches (`registration_ransac_based_on_feature_matching`), then point-to-plane ICP. For N
  views every pair is registered and the poses are composed along the maximum spanning tree of the
  pairs' ICP fitness, rooted at view 0: a two-stage multi-view baseline without pose-graph
  optimization, which uses no ground truth (not even the overlap graph). open3d's random generator
  is reseeded from (seed, sample key, pair) before each RANSAC, so a run is reproducible.

The points registered are the views' dense clouds when the sample stores them (curate
`output.store_dense`), else their keypoints. `FpfhRansacConfig` is the `baseline` section of
rap-eval's config (`--set baseline.KEY=VALUE`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from curate.archive import Sample
from rap_model import seeding
from rap_model.registration import adaptive_voxel_size

from .correspondences import view_points
from .errors import check

_RANSAC_STREAM = 0x52414E53


@dataclass(frozen=True)
class FpfhRansacConfig:
    """Radii and distances in units of the voxel size v (the open3d tutorial's choices)."""

    voxel_size: float | None = None  # v in metres; None: voxel_factor x the adaptive v_d of rap_model.registration
    voxel_factor: float = 2.0  # v = this x the adaptive v_d, when voxel_size is None
    normal_radius: float = 2.0  # x v: normal estimation
    normal_max_nn: int = 30
    feature_radius: float = 5.0  # x v: FPFH
    feature_max_nn: int = 100
    ransac_distance: float = 1.5  # x v: inlier distance of RANSAC and of its distance checker
    ransac_n: int = 3  # correspondences per RANSAC hypothesis
    edge_length_check: float = 0.9  # CorrespondenceCheckerBasedOnEdgeLength's similarity threshold
    max_iteration: int = 100_000  # RANSAC iterations at most
    confidence: float = 0.999  # RANSAC stops once this sure of its best hypothesis
    icp_distance: float = 1.0  # x v: point-to-plane ICP correspondence distance
    icp_max_iteration: int = 30  # open3d's default

    def __post_init__(self):
        check(self.voxel_size is None or self.voxel_size > 0, "voxel_size",
              f"must be positive or null, got {self.voxel_size}")
        for key in ("voxel_factor", "normal_radius", "feature_radius", "ransac_distance", "icp_distance"):
            check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")
        for key in ("normal_max_nn", "feature_max_nn", "max_iteration", "icp_max_iteration"):
            check(getattr(self, key) >= 1, key, f"must be at least 1, got {getattr(self, key)}")
        check(self.ransac_n >= 3, "ransac_n", f"must be at least 3 (a rigid pose), got {self.ransac_n}")
        check(0 < self.edge_length_check < 1, "edge_length_check", f"must be in (0, 1), got {self.edge_length_check}")
        check(0 < self.confidence < 1, "confidence", f"must be in (0, 1), got {self.confidence}")


def identity_poses(sample: Sample) -> np.ndarray:
    return np.tile(np.eye(4), (sample.n_views, 1, 1))


def fpfh_ransac_poses(sample: Sample, config: FpfhRansacConfig = FpfhRansacConfig(), seed: int = 0) -> np.ndarray:
    """Poses (N, 4, 4), view 0's frame, of the sample's views by FPFH + RANSAC + ICP (module docstring)."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # not a warning per failed pair
        return _fpfh_ransac_poses(sample, config, seed)


def _fpfh_ransac_poses(sample: Sample, config: FpfhRansacConfig, seed: int) -> np.ndarray:
    import open3d as o3d

    clouds = view_points(sample)
    voxel = config.voxel_size if config.voxel_size is not None else config.voxel_factor * adaptive_voxel_size(clouds)
    prepared = [_prepare(points, voxel, config) for points in clouds]
    n = len(prepared)
    transforms: dict[tuple[int, int], np.ndarray] = {}
    fitness = np.full((n, n), -1.0)
    for i in range(n):
        for j in range(i + 1, n):
            o3d.utility.random.seed(seeding.int_seed(seed, _RANSAC_STREAM, sample.key, i, j) % (2**31))
            transform, score = _register_pair(prepared[j], prepared[i], voxel, config)
            transforms[(i, j)] = transform  # maps view j into view i
            fitness[i, j] = fitness[j, i] = score
    return _compose_spanning_tree(n, transforms, fitness)


def _prepare(points: np.ndarray, voxel: float, config: FpfhRansacConfig):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius * voxel,
                                                                max_nn=config.normal_max_nn))
    cloud.orient_normals_towards_camera_location(np.zeros(3))  # the view's origin: its sensor
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius * voxel, max_nn=config.feature_max_nn))
    return cloud, feature


def _register_pair(source, target, voxel: float, config: FpfhRansacConfig) -> tuple[np.ndarray, float]:
    """(transform mapping source into target, ICP fitness) of two prepared views."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(source[0].points) < 3 or len(target[0].points) < 3:
        return np.eye(4), 0.0
    distance = config.ransac_distance * voxel
    coarse = reg.registration_ransac_based_on_feature_matching(
        source[0], target[0], source[1], target[1], False, distance,
        reg.TransformationEstimationPointToPoint(False), config.ransac_n,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(config.edge_length_check),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(config.max_iteration, config.confidence))
    fine = reg.registration_icp(source[0], target[0], config.icp_distance * voxel, coarse.transformation,
                                reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(max_iteration=config.icp_max_iteration))
    return np.asarray(fine.transformation, dtype=np.float64), float(fine.fitness)


def _compose_spanning_tree(n: int, transforms: dict[tuple[int, int], np.ndarray], fitness: np.ndarray) -> np.ndarray:
    """Poses in view 0's frame along the maximum-fitness spanning tree (Prim's algorithm from view 0)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    in_tree = [0]
    while len(in_tree) < n:
        outside = [j for j in range(n) if j not in in_tree]
        parent, child = max(((p, c) for p in in_tree for c in outside), key=lambda pc: fitness[pc])
        child_in_parent = transforms[(parent, child)] if parent < child else np.linalg.inv(transforms[(child, parent)])
        poses[child] = poses[parent] @ child_in_parent
        in_tree.append(child)
    return poses
