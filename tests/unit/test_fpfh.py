"""FPFH at the keypoints equals open3d's FPFH of the whole cloud read at the same points."""

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from rap_model.features import KeypointConfig, build_descriptor, select_keypoints  # noqa: E402

RADIUS = 1.0


def surface_cloud(n: int = 3000, seed: int = 0) -> np.ndarray:
    """Points on a wavy ground plane and a wall: surfaces with varied normals, as a LiDAR view has."""
    r = np.random.default_rng(seed)
    ground = r.uniform(-4, 4, size=(n // 2, 2))
    ground = np.column_stack([ground, 0.3 * np.sin(ground[:, 0]) * np.cos(ground[:, 1])])
    wall = r.uniform(-4, 4, size=(n - n // 2, 2))
    wall = np.column_stack([np.full(len(wall), 3.0) + 0.05 * wall[:, 0], wall[:, 0], 1.5 + 0.4 * wall[:, 1]])
    return np.vstack([ground, wall])


def full_cloud_fpfh(points: np.ndarray, descriptor, radius: float = RADIUS) -> np.ndarray:
    """open3d's FPFH over every point of the cloud, normals as the descriptor estimates them."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=radius * descriptor.normal_radius_factor, max_nn=descriptor.normal_max_nn))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=descriptor.max_nn))
    return np.asarray(feature.data).T


def test_keypoints_in_any_order_get_the_full_cloud_values():
    points = surface_cloud()
    descriptor = build_descriptor("fpfh")
    full = full_cloud_fpfh(points, descriptor)
    # Descending and shuffled: open3d returns rows in ascending index order, the descriptor maps them back.
    for order in (np.arange(2900, 100, -37), np.random.default_rng(1).permutation(len(points))[:200]):
        features = descriptor.compute(points, points[order], RADIUS)
        assert features.shape == (len(order), 33) and features.dtype == np.float32
        np.testing.assert_allclose(features, full[order], rtol=1e-5, atol=1e-4)
        assert np.abs(features).sum(axis=1).min() > 0  # every row is a real histogram


def test_repeated_keypoints_repeat_their_row():
    points = surface_cloud()
    descriptor = build_descriptor("fpfh")
    order = np.array([50, 7, 50, 1200, 7])
    features = descriptor.compute(points, points[order], RADIUS)
    np.testing.assert_array_equal(features[0], features[2])
    np.testing.assert_array_equal(features[1], features[4])
    assert not np.array_equal(features[0], features[3])


def test_keypoints_off_the_cloud_are_added_to_it():
    points = surface_cloud()
    descriptor = build_descriptor("fpfh")
    off = points[[10, 2000]] + np.array([0.01, -0.02, 0.005])
    keypoints = np.vstack([points[[5]], off, points[[300]]])
    features = descriptor.compute(points, keypoints, RADIUS)
    with_added = full_cloud_fpfh(np.vstack([points, off]), descriptor)
    np.testing.assert_allclose(features, with_added[[5, len(points), len(points) + 1, 300]], rtol=1e-5, atol=1e-4)


def test_no_keypoints_and_determinism():
    points = surface_cloud()
    descriptor = build_descriptor("fpfh")
    assert descriptor.compute(points, np.zeros((0, 3)), RADIUS).shape == (0, 33)
    keypoints = points[::97]
    np.testing.assert_array_equal(descriptor.compute(points, keypoints, RADIUS),
                                  descriptor.compute(points, keypoints, RADIUS))


def test_kitti_scan_keypoints_match_the_full_cloud(kitti_dataset):
    scan = np.fromfile(kitti_dataset / "sequences" / "00" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)[:, :3]
    cfg = KeypointConfig(voxel_size=0.5)
    down, keypoints = select_keypoints(scan, cfg)
    descriptor = build_descriptor("fpfh")
    full = full_cloud_fpfh(down, descriptor, cfg.patch_radius)
    index = {tuple(p): i for i, p in enumerate(down)}
    at = np.array([index[tuple(k)] for k in keypoints])
    np.testing.assert_allclose(descriptor.compute(down, keypoints, cfg.patch_radius), full[at], rtol=1e-5, atol=1e-4)
