import numpy as np
import pytest
import torch

from rap_model.checkpoint import save_checkpoint
from rap_model.geometry import make_transform, rotation_from_euler
from rap_model.model import build_model
from rap_model.registration import adaptive_voxel_size, register, register_keypoints
from rap_model.sampling import SamplerConfig


def clouds(seed=0, n_points=(2500, 2000, 1500)):
    """Overlapping windows of a smooth terrain with a wall, each in its own (random) frame."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0, 0], [30, 10], (9000, 2))
    ground = np.column_stack([xy, np.sin(0.4 * xy[:, 0]) + 0.5 * np.cos(0.7 * xy[:, 1])])
    wall_x = rng.uniform(0, 30, 3000)
    wall = np.column_stack([wall_x, 10 + 0.8 * np.sin(0.5 * wall_x), rng.uniform(-1, 4, 3000)])
    world = np.concatenate([ground, wall])
    views = []
    for n, start in zip(n_points, (0.0, 8.0, 16.0)):
        window = world[(world[:, 0] >= start) & (world[:, 0] < start + 14)]
        points = window[rng.choice(len(window), n, replace=False)]
        pose = make_transform(rotation_from_euler(rng.uniform(0, 2 * np.pi), 0.0, 0.0), points.mean(axis=0))
        views.append((points - pose[:3, 3]) @ pose[:3, :3])
    return views


@pytest.fixture(scope="module")
def fpfh_model():
    torch.manual_seed(0)
    return build_model("tiny", descriptor_dim=33, descriptor_name="fpfh").eval()


def is_rigid(poses):
    rotations = poses[:, :3, :3]
    return np.allclose(rotations @ np.swapaxes(rotations, 1, 2), np.eye(3), atol=1e-5) and np.allclose(
        np.linalg.det(rotations), 1.0, atol=1e-5
    ) and np.allclose(poses[:, 3], [0, 0, 0, 1])


def test_register_raw_clouds_with_an_untrained_model(fpfh_model):
    views = clouds()
    poses = register(views, model=fpfh_model, steps=3, seed=1)
    assert poses.shape == (3, 4, 4) and poses.dtype == np.float64
    assert np.isfinite(poses).all() and is_rigid(poses)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-5)  # the anchor: the view with most keypoints
    again = register(views, model=fpfh_model, steps=3, seed=1)
    np.testing.assert_array_equal(poses, again)
    other = register(views, model=fpfh_model, steps=3, seed=2)
    assert not np.allclose(poses, other)


def test_register_from_a_checkpoint_path_matches_the_model(fpfh_model, tmp_path):
    views = clouds(1)
    path = save_checkpoint(fpfh_model, tmp_path / "tiny")
    from_path = register(views, model=path, steps=2, device="cpu")
    from_model = register(views, model=fpfh_model, steps=2)
    np.testing.assert_allclose(from_path, from_model, atol=1e-6)


def test_register_precomputed_features_and_keeps_training_mode():
    rng = np.random.default_rng(2)
    keypoints = [rng.standard_normal((k, 3)) for k in (30, 50, 40)]
    features = [rng.standard_normal((k, 8)) for k in (30, 50, 40)]
    model = build_model("tiny", descriptor_dim=8)
    model.train()
    poses = register(keypoints, features, model=model, steps=2)
    assert model.training
    assert is_rigid(poses)
    np.testing.assert_allclose(poses[1], np.eye(4), atol=1e-5)
    result = register_keypoints(keypoints, features, model, sampler=SamplerConfig(steps=2))
    np.testing.assert_array_equal(result.poses, poses)
    assert result.anchor_view == 1 and result.rigidity_rmse > 0
    with pytest.raises(ValueError, match="8-d descriptors"):
        register(keypoints, [f[:, :5] for f in features], model=model)


def test_descriptor_mismatch_is_a_clear_error():
    model = build_model("tiny")  # trained on 32-d MiniSpinNet descriptors
    with pytest.raises(ValueError, match="minispinnet.*fpfh"):
        register(clouds(), model=model, voxel_size=0.25)


@pytest.mark.parametrize(
    "views, message",
    [
        ([np.zeros((10, 3))], "at least 2"),
        (np.zeros((10, 3)), "at least 2"),
        ([np.zeros((10, 3)), np.zeros((10, 2))], "view 1"),
        ([np.zeros((10, 3)), np.zeros((0, 3))], "view 1"),
        ([np.zeros((10, 3)), np.full((4, 3), np.inf)], "view 1"),
    ],
)
def test_bad_views(views, message, fpfh_model):
    with pytest.raises(ValueError, match=message):
        register(views, model=fpfh_model)


def test_model_is_required():
    with pytest.raises(ValueError, match="needs model"):
        register(clouds())
    with pytest.raises(ValueError, match="RAPModel or a checkpoint"):
        register(clouds(), model=42)


def test_adaptive_voxel_size_follows_the_scene_size():
    cube = lambda size: [np.array([[0.0, 0.0, 0.0], [size, size, size]])] * 2
    assert adaptive_voxel_size(cube(2.0)) == pytest.approx(2.0 / 200)  # an object or a room
    assert adaptive_voxel_size(cube(20.0)) == pytest.approx(20.0 / 400)
    assert adaptive_voxel_size(cube(80.0)) == pytest.approx(80.0 / 600)
    assert adaptive_voxel_size(cube(200.0)) == pytest.approx(0.25)
    assert adaptive_voxel_size(cube(5000.0)) == pytest.approx(0.4)  # clipped
    assert adaptive_voxel_size(cube(1e-3)) == pytest.approx(1e-4)
