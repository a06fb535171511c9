"""overlap_matrix (sparse indicator product from _SPARSE_FROM views on) equals pairwise overlap_ratio bit for bit."""

import numpy as np
import pytest

from curate.stages import overlap
from curate.stages.overlap import overlap_matrix, overlap_ratio, voxel_keys


def drifting_views(n: int, keys: int, seed: int) -> list[np.ndarray]:
    """Sorted unique keys of views along a drive: each shares part of its voxels with its neighbours."""
    r = np.random.default_rng(seed)
    return [np.unique(r.integers(i * keys // 3, i * keys // 3 + 2 * keys, size=keys)).astype(np.int64) for i in range(n)]


def pairwise(keys_list) -> np.ndarray:
    n = len(keys_list)
    return np.array([[1.0 if a == b else overlap_ratio(keys_list[a], keys_list[b]) for b in range(n)] for a in range(n)])


@pytest.mark.parametrize("n", [1, 2, 5, overlap._SPARSE_FROM, 31])
def test_equals_pairwise_iou_exactly(n):
    keys = drifting_views(n, 400, seed=n)
    matrix = overlap_matrix(keys)
    assert matrix.dtype == np.float64 and matrix.shape == (n, n)
    np.testing.assert_array_equal(matrix, pairwise(keys))
    assert np.array_equal(matrix, matrix.T)
    if n > 1:
        assert 0 < matrix[0, 1] < 1  # neighbours overlap in part
    if n > 7:
        assert matrix[0, n - 1] == 0.0  # views six or more apart share nothing


def test_sparse_path_with_empty_and_identical_views():
    keys = drifting_views(overlap._SPARSE_FROM + 2, 300, seed=7)
    keys[3] = np.zeros(0, dtype=np.int64)
    keys[5] = keys[4].copy()
    matrix = overlap_matrix(keys)
    np.testing.assert_array_equal(matrix, pairwise(keys))
    assert matrix[3, 3] == 1.0 and matrix[3].sum() == 1.0 and matrix[4, 5] == 1.0


def test_sparse_path_all_empty_is_the_identity():
    np.testing.assert_array_equal(overlap_matrix([np.zeros(0, np.int64)] * overlap._SPARSE_FROM),
                                  np.eye(overlap._SPARSE_FROM))


def test_sparse_path_on_real_voxel_keys():
    r = np.random.default_rng(0)
    clouds = [r.normal(loc=(i * 2.0, 0, 0), scale=3.0, size=(2000, 3)) for i in range(overlap._SPARSE_FROM + 1)]
    keys = [voxel_keys(c, 0.5) for c in clouds]
    np.testing.assert_array_equal(overlap_matrix(keys), pairwise(keys))


def test_sparse_path_rejects_unsorted_keys():
    keys = drifting_views(overlap._SPARSE_FROM, 50, seed=1)
    keys[2] = keys[2][::-1].copy()
    with pytest.raises(ValueError, match="sorted and unique"):
        overlap_matrix(keys)
