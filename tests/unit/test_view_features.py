"""Per-view features as curation computes them (curate.stages.features): RAP's extraction convention of a
gravity-aligned view, patches from the unfiltered cloud, FPS from a seeded start."""

from __future__ import annotations

import numpy as np
import pytest

from curate.config import build_config
from curate.stages.features import describe_view, descriptor_identity
from rap_model.features import KeypointConfig, build_descriptor, extract_view_features, select_keypoints
from rap_model.features.keypoints import farthest_point_sampling, fps_start

FEW = {"features": {"k_min": 24, "k_max": 48}}  # few keypoints: MiniSpinNet on CPU stays fast


def rotation_x(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


@pytest.fixture(scope="module")
def kitti_scan(kitti_dataset):
    """(points, world-from-LiDAR pose) of KITTI 00 frame 0."""
    from curate.sources import open_source

    source = open_source("kitti", kitti_dataset, "00")
    return source.read(0).points, source.poses[0]


def test_tilted_copy_gets_the_level_scans_descriptors(kitti_scan):
    """A scan whose pose is tilted 30 degrees about x, with its points rotated back, is the same world geometry:
    under the gravity convention it gets the same keypoints (in its own frame) and descriptors; described in
    the view's frame it does not."""
    points, pose = kitti_scan
    tilt = rotation_x(30.0)
    tilted_pose = pose.copy()
    tilted_pose[:3, :3] = pose[:3, :3] @ tilt
    tilted_points = (points.astype(np.float64) @ tilt).astype(np.float32)  # tilt.T @ p per point

    gravity = build_config("kitti", "scan", ("test", FEW))
    level = describe_view(points, gravity, seed=5, pose=pose)
    tilted = describe_view(tilted_points, gravity, seed=5, pose=tilted_pose)
    assert len(level.keypoints) == len(tilted.keypoints) == 48
    np.testing.assert_allclose(tilted.keypoints.astype(np.float64) @ tilt.T, level.keypoints, atol=1e-4)
    np.testing.assert_allclose(tilted.features, level.features, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(level.features, axis=1), 1.0, atol=1e-5)

    view = build_config("kitti", "scan", ("test", FEW), ("test", {"descriptor": {"frame": "view"}}))
    level_v = describe_view(points, view, seed=5, pose=pose)
    tilted_v = describe_view(tilted_points, view, seed=5, pose=tilted_pose)
    assert np.abs(tilted_v.features - level_v.features).max() > 0.1


def test_translation_of_the_pose_does_not_change_the_view(kitti_scan):
    points, pose = kitti_scan
    config = build_config("kitti", "scan", ("test", FEW))
    moved = pose.copy()
    moved[:3, 3] += [100.0, -40.0, 3.0]
    a, b = describe_view(points, config, seed=1, pose=pose), describe_view(points, config, seed=1, pose=moved)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.features, b.features)


def test_identity_names_the_extraction_convention():
    config = build_config("kitti", "scan")
    identity = descriptor_identity(config)
    assert identity["name"] == "minispinnet" and identity["weights"] == "packaged:minispinnet_3dmatch"
    assert (identity["convention"], identity["patch_neighbours"], identity["frame"], identity["patch_context"]) == (
        "rap", 512, "gravity", "unfiltered")
    assert identity["radius"] == 5.0
    other = build_config("kitti", "scan", ("test", {"features": {"patch_context": "filtered"}}))
    assert descriptor_identity(other) != identity
    fpfh = descriptor_identity(build_config("kitti", "scan", ("test", {"descriptor": {"name": "fpfh"}})))
    assert fpfh["name"] == "fpfh" and fpfh["dim"] == 33


def test_patches_come_from_the_unfiltered_view():
    """An isolated cluster is dropped by the outlier filter: no keypoint lies on it, but with the unfiltered
    context it is inside the patches of the keypoints near it and changes their descriptors."""
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-4, 4, (6000, 2)), rng.normal(0, 0.01, 6000)]
    stray = np.array([[0.3, 0.2, 0.9], [-0.2, 0.4, 0.8], [0.1, -0.3, 1.0]])  # far above the plane, sparse
    points = np.vstack([plane, stray]).astype(np.float32)
    descriptor = build_descriptor("fpfh")
    cfg = KeypointConfig(voxel_size=0.1, k_min=16, k_max=16, patch_radius_factor=15.0)
    down, keypoints = select_keypoints(points, cfg)
    assert not np.isin(stray.astype(np.float32), down).all(axis=1).any()
    unfiltered = extract_view_features(points, cfg, descriptor, seed=0)
    filtered = extract_view_features(points, KeypointConfig(**{**cfg.to_dict(), "patch_context": "filtered"}), descriptor, seed=0)
    np.testing.assert_array_equal(unfiltered.keypoints, filtered.keypoints)
    assert not np.allclose(unfiltered.features, filtered.features)


def test_fps_start_is_drawn_from_the_seed():
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-10, 10, (3000, 3)).astype(np.float32)
    cfg = KeypointConfig()
    starts = {fps_start(len(cloud), cfg, seed) for seed in range(8)}
    assert len(starts) > 1 and all(0 <= s < len(cloud) for s in starts)
    assert fps_start(len(cloud), cfg, 3) == fps_start(len(cloud), cfg, 3)
    assert fps_start(len(cloud), KeypointConfig(fps_start="first"), 3) == 0
    picked = farthest_point_sampling(cloud, 10, start=fps_start(len(cloud), cfg, 3))
    assert picked[0] == fps_start(len(cloud), cfg, 3)
    np.testing.assert_array_equal(select_keypoints(cloud, cfg, seed=3)[1], select_keypoints(cloud, cfg, seed=3)[1])
    assert not np.array_equal(select_keypoints(cloud, cfg, seed=3)[1], select_keypoints(cloud, cfg, seed=4)[1])
    with pytest.raises(ValueError, match="FPS start 3000 is outside the cloud of 3000 points"):
        farthest_point_sampling(cloud, 10, start=3000)


def test_bad_rotation_is_refused():
    with pytest.raises(ValueError, match=r"view rotation must have shape \(3, 3\)"):
        extract_view_features(np.zeros((10, 3), np.float32), KeypointConfig(), build_descriptor("fpfh"), rotation=np.eye(4))


def test_without_torch_the_default_descriptor_names_the_fix():
    """curate's core install has no torch: the default MiniSpinNet then stops with one line naming the extra
    and --descriptor fpfh (torch hidden from a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['torch'] = None\n"
            "from curate.config import DescriptorConfig\n"
            "from curate.errors import CurationError\n"
            "try:\n    DescriptorConfig().build()\nexcept CurationError as e:\n    print(e)\n"
            "print(DescriptorConfig(name='fpfh').build().dim)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "descriptor minispinnet needs torch (pip install 'rap-train[model]'), or pass --descriptor fpfh", "33"]
