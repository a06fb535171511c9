import numpy as np
import pytest
import torch

from rap_model.canonical import CanonicalConfig, canonicalize, lift_poses, pack_samples
from rap_model.geometry import invert_transform, kabsch_numpy, make_transform, transform_points, uniform_rotation


def views_with_poses(seed=0, sizes=(40, 55, 30), dim=6):
    """Keypoints of one world cloud seen from random poses: each view holds its points in its own frame."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(-20.0, 20.0, (sum(sizes), 3)) * [1.0, 1.0, 0.2]
    poses = np.stack([make_transform(uniform_rotation(rng), rng.uniform(-30, 30, 3)) for _ in sizes])
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    keypoints = [transform_points(invert_transform(p), world[a:b]) for p, a, b in zip(poses, offsets[:-1], offsets[1:])]
    features = [rng.standard_normal((k, dim)).astype(np.float32) for k in sizes]
    return keypoints, features, poses


def per_view_fit(sample):
    """Kabsch of each view's condition points onto its target points: (rotations, translations, max residual)."""
    offsets = sample.view_offsets
    rotations, translations, residual = [], [], 0.0
    for a, b in zip(offsets[:-1], offsets[1:]):
        r, t = kabsch_numpy(sample.cond[a:b], sample.x0[a:b])
        rotations.append(r)
        translations.append(t)
        residual = max(residual, np.abs(sample.cond[a:b] @ r.T + t - sample.x0[a:b]).max())
    return np.stack(rotations), np.stack(translations), residual


@pytest.mark.parametrize("train, rotation", [(False, "yaw_tilt"), (True, "yaw_tilt"), (True, "so3")])
def test_round_trip_recovers_the_relative_poses(train, rotation):
    keypoints, features, poses = views_with_poses()
    sample = canonicalize(keypoints, features, poses, train=train, config=CanonicalConfig(rotation=rotation), rng=7)
    rotations, translations, residual = per_view_fit(sample)
    assert residual < 1e-5  # the target is a rigid image of each condition view
    lifted = lift_poses(sample, rotations, translations)
    expected = invert_transform(poses[sample.anchor_view]) @ poses
    np.testing.assert_allclose(lifted, expected, atol=1e-4)
    np.testing.assert_allclose(lifted[sample.anchor_view], np.eye(4), atol=1e-6)


def test_condition_points_come_from_the_stored_similarities():
    keypoints, features, poses = views_with_poses(1)
    sample = canonicalize(keypoints, features, poses, train=True, rng=3)
    offsets = sample.view_offsets
    for i, (a, b) in enumerate(zip(offsets[:-1], offsets[1:])):
        mapped = transform_points(sample.canonical_from_view[i], keypoints[i])
        np.testing.assert_allclose(mapped, sample.cond[a:b], atol=1e-5)
        np.testing.assert_allclose(sample.cond[a:b].mean(axis=0), 0.0, atol=1e-6)  # each view centred
    np.testing.assert_allclose(sample.x0.mean(axis=0), 0.0, atol=1e-6)  # target centred on the sample


def test_scale_rule():
    keypoints, features, poses = views_with_poses(2)
    anchor = keypoints[1]  # the largest view
    inference = canonicalize(keypoints, features)
    assert np.isclose(inference.scale, 1.5 * np.abs(anchor - anchor.mean(axis=0)).max())
    ratios = []
    for seed in range(40):
        sample = canonicalize(keypoints, features, train=True, config=CanonicalConfig(rotation="so3"), rng=seed)
        a, b = sample.view_offsets[1], sample.view_offsets[2]
        rotated_extent = np.abs(sample.cond[a:b]).max() * sample.scale  # max |coordinate| of the centred, rotated anchor
        ratios.append(sample.scale / (1.5 * rotated_extent))
    assert 0.9 <= min(ratios) and max(ratios) <= 1.1 and max(ratios) - min(ratios) > 0.1
    no_jitter = canonicalize(keypoints, features, train=True, config=CanonicalConfig(scale_jitter=(1.0, 1.0)), rng=0)
    a, b = no_jitter.view_offsets[1], no_jitter.view_offsets[2]
    assert np.isclose(np.abs(no_jitter.cond[a:b]).max(), 1 / 1.5, atol=1e-6)


def test_anchor_is_the_view_with_most_points_first_on_ties():
    keypoints, features, _ = views_with_poses(3, sizes=(20, 35, 35, 10))
    sample = canonicalize(keypoints, features)
    assert sample.anchor_view == 1
    np.testing.assert_array_equal(sample.anchor, np.repeat([False, True, False, False], [20, 35, 35, 10]))
    np.testing.assert_array_equal(sample.view_sizes, [20, 35, 35, 10])


def test_inference_mode_keeps_view_orientation():
    keypoints, features, _ = views_with_poses(4)
    sample = canonicalize(keypoints, features)
    assert sample.x0 is None
    for transform in sample.canonical_from_view:
        np.testing.assert_allclose(transform[:3, :3] * sample.scale, np.eye(3), atol=1e-12)


def test_training_rotation_is_yaw_with_small_tilt():
    keypoints, features, _ = views_with_poses(5)
    tilts, yaws = [], []
    for seed in range(60):
        sample = canonicalize(keypoints, features, train=True, rng=seed)
        for transform in sample.canonical_from_view:
            r = transform[:3, :3] * sample.scale
            tilts.append(np.degrees(np.arccos(np.clip(r[2, 2], -1, 1))))  # angle between rotated and original z
            yaws.append(np.degrees(np.arctan2(r[1, 0], r[0, 0])))
    assert max(tilts) <= np.degrees(np.arccos(np.cos(np.radians(10)) ** 2)) + 1e-6  # roll, pitch within +-10
    assert max(tilts) > 5.0
    assert min(yaws) < -150 and max(yaws) > 150  # yaw covers the circle
    full = [canonicalize(keypoints, features, train=True, config=CanonicalConfig(rotation="so3"), rng=s) for s in range(20)]
    assert max(np.degrees(np.arccos(np.clip(f.canonical_from_view[0][2, 2] * f.scale, -1, 1))) for f in full) > 45.0


def test_training_is_deterministic_for_a_seed():
    keypoints, features, poses = views_with_poses(6)
    a = canonicalize(keypoints, features, poses, train=True, rng=11)
    b = canonicalize(keypoints, features, poses, train=True, rng=np.random.default_rng(11))
    c = canonicalize(keypoints, features, poses, train=True, rng=12)
    np.testing.assert_array_equal(a.cond, b.cond)
    np.testing.assert_array_equal(a.x0, b.x0)
    assert a.scale == b.scale
    assert not np.allclose(a.cond, c.cond)
    np.testing.assert_array_equal(canonicalize(keypoints, features).cond, canonicalize(keypoints, features).cond)


def test_permuting_views_permutes_the_sample():
    keypoints, features, poses = views_with_poses(7)
    order = [2, 0, 1]
    a = canonicalize(keypoints, features, poses)
    b = canonicalize([keypoints[i] for i in order], [features[i] for i in order], poses[order])
    offsets = a.view_offsets
    permuted = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in order])
    np.testing.assert_allclose(b.cond, a.cond[permuted], atol=1e-6)
    np.testing.assert_allclose(b.x0, a.x0[permuted], atol=1e-6)
    np.testing.assert_array_equal(b.anchor, a.anchor[permuted])


@pytest.mark.parametrize(
    "keypoints, features, poses, message",
    [
        ([], [], None, "no views"),
        ([np.zeros((0, 3))], [np.zeros((0, 4))], None, "view 0"),
        ([np.ones((3, 2))], [np.zeros((3, 4))], None, "view 0"),
        ([np.ones((3, 3)), np.ones((2, 3))], [np.zeros((3, 4)), np.zeros((3, 4))], None, "view 1: features"),
        ([np.ones((3, 3)), np.ones((2, 3))], [np.zeros((3, 4)), np.zeros((2, 5))], None, "feature dim"),
        ([np.ones((3, 3))], [np.zeros((3, 4)), np.zeros((3, 4))], None, "feature arrays"),
        ([np.full((3, 3), np.nan)], [np.zeros((3, 4))], None, "NaN"),
        ([np.ones((3, 3))], [np.zeros((3, 4))], None, "zero extent"),
        ([np.eye(3)], [np.zeros((3, 4))], np.eye(4)[None].repeat(2, 0), "poses"),
    ],
)
def test_bad_input_is_rejected(keypoints, features, poses, message):
    with pytest.raises(ValueError, match=message):
        canonicalize(keypoints, features, poses)


def test_bad_config_and_missing_rng():
    with pytest.raises(ValueError, match="rotation"):
        CanonicalConfig(rotation="full")
    with pytest.raises(ValueError, match="scale_jitter"):
        CanonicalConfig(scale_jitter=(1.1, 0.9))
    keypoints, features, _ = views_with_poses(8)
    with pytest.raises(ValueError, match="rng"):
        canonicalize(keypoints, features, train=True)
    sample = canonicalize(keypoints, features)
    with pytest.raises(ValueError, match="lift_poses"):
        lift_poses(sample, np.zeros((2, 3, 3)), np.zeros((2, 3)))


def test_pack_samples():
    k1, f1, p1 = views_with_poses(9, sizes=(10, 14))
    k2, f2, p2 = views_with_poses(10, sizes=(5, 7, 6))
    a, b = canonicalize(k1, f1, p1), canonicalize(k2, f2, p2)
    batch = pack_samples([a, b])
    assert batch.n_samples == 2 and batch.n_views == 5 and batch.n_tokens == 42
    assert batch.cu_views.dtype == torch.int32 and batch.cu_samples.dtype == torch.int32
    np.testing.assert_array_equal(batch.cu_views.numpy(), [0, 10, 24, 29, 36, 42])
    np.testing.assert_array_equal(batch.cu_samples.numpy(), [0, 24, 42])
    np.testing.assert_array_equal(batch.cu_sample_views.numpy(), [0, 2, 5])
    np.testing.assert_allclose(batch.scales.numpy(), [a.scale, b.scale], rtol=1e-6)
    assert batch.cond.dtype == torch.float32 and batch.features.shape == (42, 6)
    np.testing.assert_array_equal(batch.x0.numpy(), np.concatenate([a.x0, b.x0]))
    np.testing.assert_array_equal(batch.anchor.numpy(), np.concatenate([a.anchor, b.anchor]))
    moved = batch.to("cpu")
    assert torch.equal(moved.cond, batch.cond)
    assert pack_samples([canonicalize(k1, f1)]).x0 is None
    with pytest.raises(ValueError, match="no target"):
        pack_samples([a, canonicalize(k2, f2)])
    with pytest.raises(ValueError, match="feature dims"):
        pack_samples([a, canonicalize(k2, [f[:, :3] for f in f2])])
    with pytest.raises(ValueError, match="no samples"):
        pack_samples([])
