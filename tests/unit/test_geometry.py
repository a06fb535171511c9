import numpy as np
import pytest
import torch

from rap_model.geometry import (
    apply_segment_transforms,
    invert_transform,
    kabsch,
    kabsch_numpy,
    make_transform,
    rotation_from_euler,
    segment_ids,
    segment_kabsch,
    segment_mean,
    transform_points,
    transform_scale,
    uniform_rotation,
)


def _is_rotation(r, atol=1e-9):
    r = np.asarray(r, dtype=np.float64)
    return np.allclose(r @ r.T, np.eye(3), atol=atol) and np.isclose(np.linalg.det(r), 1.0, atol=atol)


def test_kabsch_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    rotation = uniform_rotation(rng)
    source = rng.standard_normal((40, 3))
    target = source @ rotation.T + [1.0, -2.0, 3.0]
    r, t = kabsch_numpy(source, target)
    np.testing.assert_allclose(r, rotation, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-12)


def test_kabsch_is_batched_and_matches_each_set():
    rng = np.random.default_rng(1)
    rotations = np.stack([uniform_rotation(rng) for _ in range(6)]).reshape(2, 3, 3, 3)
    source = rng.standard_normal((2, 3, 20, 3))
    target = np.einsum("abij,abnj->abni", rotations, source) + rng.standard_normal((2, 3, 1, 3))
    r, t = kabsch(torch.from_numpy(source), torch.from_numpy(target))
    assert r.shape == (2, 3, 3, 3) and t.shape == (2, 3, 3) and r.dtype == torch.float64
    np.testing.assert_allclose(r.numpy(), rotations, atol=1e-10)


def test_kabsch_weights_ignore_outliers():
    rng = np.random.default_rng(2)
    rotation = uniform_rotation(rng)
    source = rng.standard_normal((30, 3))
    target = source @ rotation.T
    target[:5] += 10.0 * rng.standard_normal((5, 3))  # corrupted correspondences
    weights = np.ones(30)
    weights[:5] = 0.0
    r, t = kabsch_numpy(source, target, weights)
    np.testing.assert_allclose(r, rotation, atol=1e-10)
    np.testing.assert_allclose(t, 0.0, atol=1e-10)
    r_unweighted, _ = kabsch_numpy(source, target)
    assert not np.allclose(r_unweighted, rotation, atol=1e-3)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    source = rng.standard_normal((25, 3))
    mirrored = source * [1.0, 1.0, -1.0]  # best orthogonal fit is a reflection
    r, _ = kabsch_numpy(source, mirrored)
    assert _is_rotation(r)


@pytest.mark.parametrize(
    "source, target",
    [
        (np.zeros((6, 3)), np.ones((6, 3))),  # coincident points
        (np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 0.0, 0.0]])),  # a single point
    ],
)
def test_kabsch_degenerate_points_give_identity_and_centroid_shift(source, target):
    r, t = kabsch_numpy(source, target)
    np.testing.assert_array_equal(r, np.eye(3))
    np.testing.assert_allclose(t, target.mean(axis=0) - source.mean(axis=0))


def test_kabsch_zero_weights_are_finite_identity():
    rng = np.random.default_rng(4)
    r, t = kabsch_numpy(rng.standard_normal((8, 3)), rng.standard_normal((8, 3)), np.zeros(8))
    np.testing.assert_array_equal(r, np.eye(3))
    np.testing.assert_array_equal(t, np.zeros(3))


def test_kabsch_collinear_points_align_the_line():
    rng = np.random.default_rng(5)
    rotation = uniform_rotation(rng)
    line = np.outer(np.linspace(-1.0, 2.0, 7), [0.3, -0.5, 0.8])
    target = line @ rotation.T + [4.0, 0.0, -1.0]
    r, t = kabsch_numpy(line, target)
    assert np.isfinite(r).all() and np.isfinite(t).all()
    assert _is_rotation(r)
    np.testing.assert_allclose(line @ r.T + t, target, atol=1e-9)


def test_segment_kabsch_handles_segments_independently_in_float32():
    rng = np.random.default_rng(6)
    sizes = [12, 1, 30, 0, 7]
    rotations = [uniform_rotation(rng) for _ in sizes]
    source = rng.standard_normal((sum(sizes), 3)).astype(np.float32)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    target = np.concatenate(
        [source[a:b] @ r.T + i for i, (a, b, r) in enumerate(zip(offsets[:-1], offsets[1:], rotations))]
    ).astype(np.float32)
    r, t = segment_kabsch(torch.from_numpy(source), torch.from_numpy(target), torch.from_numpy(offsets))
    assert r.dtype == torch.float32 and r.shape == (5, 3, 3)
    for i in (0, 2, 4):
        np.testing.assert_allclose(r[i].numpy(), rotations[i], atol=1e-5)
        np.testing.assert_allclose(t[i].numpy(), [i, i, i], atol=1e-5)
    np.testing.assert_array_equal(r[1].numpy(), np.eye(3))  # a single point: identity, pure shift
    np.testing.assert_array_equal(r[3].numpy(), np.eye(3))  # an empty segment
    moved = apply_segment_transforms(torch.from_numpy(source), r, t, torch.from_numpy(offsets))
    np.testing.assert_allclose(moved.numpy(), target, atol=1e-5)


def test_kabsch_rejects_bad_input():
    with pytest.raises(ValueError, match="source and target"):
        kabsch_numpy(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="source and target"):
        kabsch_numpy(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="non-negative"):
        kabsch_numpy(np.zeros((4, 3)), np.zeros((4, 3)), -np.ones(4))
    with pytest.raises(ValueError, match="weights"):
        kabsch_numpy(np.zeros((4, 3)), np.zeros((4, 3)), np.ones(3))


def test_segment_helpers():
    offsets = torch.tensor([0, 2, 2, 5])
    np.testing.assert_array_equal(segment_ids(offsets).numpy(), [0, 0, 2, 2, 2])
    means = segment_mean(torch.tensor([1.0, 3.0, 1.0, 2.0, 3.0]), offsets)
    np.testing.assert_allclose(means.numpy(), [2.0, 0.0, 2.0])


def test_similarity_transforms_compose_and_invert():
    rng = np.random.default_rng(7)
    transform = make_transform(uniform_rotation(rng), rng.standard_normal(3), scale=0.25)
    assert np.isclose(transform_scale(transform), 0.25)
    np.testing.assert_allclose(invert_transform(transform) @ transform, np.eye(4), atol=1e-12)
    points = rng.standard_normal((10, 3))
    round_trip = transform_points(invert_transform(transform), transform_points(transform, points))
    np.testing.assert_allclose(round_trip, points, atol=1e-12)
    batch = np.stack([transform, make_transform(np.eye(3), [1.0, 2.0, 3.0])])
    np.testing.assert_allclose(invert_transform(batch) @ batch, np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-12)
    with pytest.raises(ValueError, match="scale"):
        make_transform(np.eye(3), np.zeros(3), scale=0.0)


def test_rotations():
    yaw = rotation_from_euler(np.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(yaw @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert _is_rotation(rotation_from_euler(0.3, -0.2, 0.1))
    rng = np.random.default_rng(8)
    draws = np.stack([uniform_rotation(rng) for _ in range(4000)])
    assert all(_is_rotation(r) for r in draws[:50])
    # E[R] = 0 for the uniform (Haar) distribution on SO(3); a biased sampler would not average out.
    assert np.abs(draws.mean(axis=0)).max() < 0.05
    np.testing.assert_array_equal(uniform_rotation(np.random.default_rng(9)), uniform_rotation(np.random.default_rng(9)))
