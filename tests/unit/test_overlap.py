import numpy as np
import pytest

from curate.stages.overlap import is_connected, overlap_matrix, overlap_ratio, union_keys, voxel_keys


def cells(*ijk, voxel=1.0):
    """Points at the centres of the given integer voxels."""
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * voxel


def test_voxel_keys_are_sorted_unique_and_one_per_voxel():
    points = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3], [-0.1, 0.0, 0.0], [5.0, -3.2, 7.7], [-1e3, 2e3, -5e2]])
    keys = voxel_keys(points, 1.0)
    assert keys.dtype == np.int64 and np.all(np.diff(keys) > 0)
    assert len(keys) == 4  # the first two points share voxel (0, 0, 0)
    # Different voxels never collide, including negative indices and every axis.
    neighbours = cells(*[(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])
    assert len(voxel_keys(neighbours, 1.0)) == 27


def test_voxel_keys_with_a_pose_equal_keys_of_the_transformed_points():
    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, size=(500, 3))
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [100.0, -40.0, 2.0]
    world = points @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_array_equal(voxel_keys(points, 0.5, pose), voxel_keys(world, 0.5))


def test_voxel_keys_reject_bad_input():
    with pytest.raises(ValueError, match="voxel indices"):
        voxel_keys(np.array([[2.0e6, 0.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="positive"):
        voxel_keys(np.zeros((1, 3)), 0.0)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        voxel_keys(np.zeros((4, 2)), 1.0)


def test_overlap_ratio_is_voxel_iou():
    a = voxel_keys(cells((0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)), 1.0)
    b = voxel_keys(cells((2, 0, 0), (3, 0, 0), (4, 0, 0)), 1.0)
    far = voxel_keys(cells((50, 50, 50)), 1.0)
    empty = np.empty(0, dtype=np.int64)
    assert overlap_ratio(a, b) == pytest.approx(2 / 5)
    assert overlap_ratio(b, a) == pytest.approx(2 / 5)
    assert overlap_ratio(a, a) == 1.0
    assert overlap_ratio(a, far) == 0.0
    assert overlap_ratio(a, empty) == 0.0 and overlap_ratio(empty, empty) == 0.0


def test_overlap_ratio_matches_set_arithmetic_on_random_sets():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = np.unique(rng.integers(-500, 500, size=rng.integers(1, 300)))
        b = np.unique(rng.integers(-500, 500, size=rng.integers(1, 300)))
        sa, sb = set(a.tolist()), set(b.tolist())
        assert overlap_ratio(a, b) == pytest.approx(len(sa & sb) / len(sa | sb))


def test_overlap_ratio_rejects_unsorted_or_wrong_dtype():
    with pytest.raises(ValueError, match="sorted and unique"):
        overlap_ratio(np.array([3, 1], dtype=np.int64), np.array([1], dtype=np.int64))
    with pytest.raises(ValueError, match="int64"):
        overlap_ratio(np.array([1.0, 2.0]), np.array([1], dtype=np.int64))


def test_overlap_matrix_is_symmetric_with_unit_diagonal():
    keys = [voxel_keys(cells(*[(i, 0, 0) for i in range(s, s + 4)]), 1.0) for s in (0, 2, 3, 10)]
    matrix = overlap_matrix(keys)
    assert matrix.shape == (4, 4)
    np.testing.assert_array_equal(matrix, matrix.T)
    np.testing.assert_array_equal(np.diag(matrix), 1.0)
    assert matrix[0, 1] == pytest.approx(2 / 6) and matrix[1, 2] == pytest.approx(3 / 5)
    assert matrix[0, 2] == pytest.approx(1 / 7) and matrix[0, 3] == 0.0


def test_union_keys_of_keyframes_is_the_submap():
    parts = [voxel_keys(cells((i, 0, 0), (i + 1, 0, 0)), 1.0) for i in range(5)]
    whole = voxel_keys(cells(*[(i, 0, 0) for i in range(6)]), 1.0)
    np.testing.assert_array_equal(union_keys(parts), whole)
    assert union_keys([]).dtype == np.int64 and len(union_keys([])) == 0
    rng = np.random.default_rng(0)  # many overlapping runs, in any order, with a single-key and an empty one
    runs = [np.unique(rng.integers(s, s + 500, 300)) for s in rng.integers(0, 2000, 40)]
    runs += [np.array([7], np.int64), np.empty(0, np.int64)]
    np.testing.assert_array_equal(union_keys(runs), np.unique(np.concatenate(runs)))


def test_is_connected():
    chain = np.array([[1.0, 0.02, 0.0], [0.02, 1.0, 0.01], [0.0, 0.01, 1.0]])
    assert is_connected(chain, 0.01)  # an edge where the ratio equals eps
    assert not is_connected(chain, 0.015)  # node 2 is isolated
    split = np.array([[1.0, 0.5, 0, 0], [0.5, 1.0, 0, 0], [0, 0, 1.0, 0.5], [0, 0, 0.5, 1.0]])
    assert not is_connected(split, 0.01)
    assert is_connected(np.ones((1, 1)), 0.5)
    with pytest.raises(ValueError, match="square"):
        is_connected(np.ones((2, 3)), 0.1)
    with pytest.raises(ValueError, match="square"):
        is_connected(np.ones((0, 0)), 0.1)


def test_overlap_subsample_is_seeded_and_bounded():
    from curate.stages.overlap import overlap_subsample

    points = np.random.default_rng(0).uniform(-50, 50, (30000, 3))
    a = overlap_subsample(points, 20000, np.random.default_rng(1))
    b = overlap_subsample(points, 20000, np.random.default_rng(1))
    c = overlap_subsample(points, 20000, np.random.default_rng(2))
    assert a.shape == (20000, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    assert len(np.unique(a, axis=0)) == 20000 and np.isin(a[:, 0], points[:, 0]).all()  # distinct points of the cloud
    assert overlap_subsample(points, None, np.random.default_rng(1)) is points
    np.testing.assert_array_equal(overlap_subsample(points[:100], 20000, np.random.default_rng(1)), points[:100])
    # Fewer points keep fewer sparse voxels: the subsampled IoU of a cloud with itself shifted differs from the exact one.
    shifted = points + [1.0, 0.0, 0.0]
    exact = overlap_ratio(voxel_keys(points, 2.0), voxel_keys(shifted, 2.0))
    sampled = overlap_ratio(voxel_keys(a, 2.0), voxel_keys(overlap_subsample(shifted, 20000, np.random.default_rng(1)), 2.0))
    assert 0 < sampled < exact
