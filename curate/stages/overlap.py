"""Overlap between views as the paper defines it: voxel IoU on a world-frame grid of size v_overlap
(occupied voxels in the intersection over occupied voxels in the union).

A view is reduced to the sorted unique int64 keys of its occupied voxels. The grid is fixed in the
world frame, so a submap's keys are the union of its keyframes' keys.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

_BITS = 21  # per axis; three axes fill 63 bits of an int64
_OFFSET = 1 << (_BITS - 1)  # voxel indices in [-2^20, 2^20) are stored shifted to be non-negative


def voxel_keys(points: np.ndarray, voxel_size: float, pose: np.ndarray | None = None) -> np.ndarray:
    """Sorted unique int64 keys of the voxels occupied by `points` ((P, 3); world frame, or the frame
    whose world-from-frame `pose` is given)."""
    if voxel_size <= 0:
        raise ValueError(f"overlap: voxel_size must be positive, got {voxel_size}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"overlap: points must have shape (P, 3), got {points.shape}")
    if pose is not None:
        pose = np.asarray(pose, dtype=np.float64)
        points = points @ pose[:3, :3].T + pose[:3, 3]
    return np.unique(pack_voxel_index(np.floor(points / voxel_size).astype(np.int64), voxel_size))


def pack_voxel_index(index: np.ndarray, voxel_size: float) -> np.ndarray:
    """(P,) int64 keys of (P, 3) int64 voxel indices (`voxel_size` only names the grid in the error);
    keys sort as the indices do lexicographically."""
    if len(index) and (index.min() < -_OFFSET or index.max() >= _OFFSET):
        raise ValueError(
            f"overlap: points span voxel indices [{index.min()}, {index.max()}] at {voxel_size} m; "
            f"keys hold [{-_OFFSET}, {_OFFSET - 1}] per axis"
        )
    index = index + _OFFSET
    return (index[:, 0] << (2 * _BITS)) | (index[:, 1] << _BITS) | index[:, 2]


def unpack_voxel_index(keys: np.ndarray) -> np.ndarray:
    """(P, 3) int64 voxel indices of pack_voxel_index's keys."""
    mask = (1 << _BITS) - 1
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([keys >> (2 * _BITS), (keys >> _BITS) & mask, keys & mask], axis=1) - _OFFSET


def union_keys(keys_list: Sequence[np.ndarray]) -> np.ndarray:
    """Keys of the union of several views (a submap from its keyframes).

    The inputs are sorted runs: a stable sort (timsort) merges them in about linear time, where
    np.unique's quicksort starts from scratch (~9x slower for 600 keyframes; bench/overlap.py)."""
    return merge_sorted_runs([_checked(keys) for keys in keys_list])


def merge_sorted_runs(keys_list: Sequence[np.ndarray]) -> np.ndarray:
    """union_keys without checking its inputs (for keys this module made, as IntervalKeys' blocks)."""
    if len(keys_list) == 0:
        return np.empty(0, dtype=np.int64)
    if len(keys_list) == 1:
        return keys_list[0]
    merged = np.sort(np.concatenate(keys_list), kind="stable")
    first = np.empty(len(merged), dtype=bool)
    first[:1] = True
    np.not_equal(merged[1:], merged[:-1], out=first[1:])
    return merged[first]


def _checked(keys: np.ndarray) -> np.ndarray:
    keys = np.asarray(keys)
    if keys.dtype != np.int64 or keys.ndim != 1:
        raise ValueError(f"overlap: voxel keys must be a 1-D int64 array, got {keys.dtype} {keys.shape}")
    if len(keys) > 1 and not np.all(keys[1:] > keys[:-1]):
        raise ValueError("overlap: voxel keys must be sorted and unique (use voxel_keys)")
    return keys


def overlap_ratio(keys_a: np.ndarray, keys_b: np.ndarray) -> float:
    """|A ∩ B| / |A ∪ B| of two sorted unique key arrays (0 when both are empty)."""
    small, large = sorted((_checked(keys_a), _checked(keys_b)), key=len)
    if len(small) == 0:
        return 0.0
    position = np.minimum(np.searchsorted(large, small), len(large) - 1)
    shared = int(np.count_nonzero(large[position] == small))
    return shared / (len(small) + len(large) - shared)


_SPARSE_FROM = 10  # views; measured crossover of the sparse product and pairwise intersections


def overlap_matrix(keys_list: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) float64 symmetric matrix of pairwise voxel IoU, 1 on the diagonal.

    From N = _SPARSE_FROM views on, all pairs at once: the views' one-hot indicator rows over their
    distinct voxels (a sparse (N, M) matrix) times its transpose count every pair's shared voxels;
    the division is the one overlap_ratio makes, so the values are the same to the last bit. Below
    that the pair-by-pair intersections cost no more (bench/overlap.py)."""
    n = len(keys_list)
    matrix = np.eye(n, dtype=np.float64)
    if n < _SPARSE_FROM:
        for a in range(n):
            for b in range(a + 1, n):
                matrix[a, b] = matrix[b, a] = overlap_ratio(keys_list[a], keys_list[b])
        return matrix
    shared = _shared_counts([_checked(keys) for keys in keys_list])
    sizes = np.diag(shared).astype(np.int64)
    union = sizes[:, None] + sizes[None, :] - shared
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, shared / np.maximum(union, 1), 0.0)
    off_diagonal = ~np.eye(n, dtype=bool)
    matrix[off_diagonal] = iou[off_diagonal]
    return matrix


def _shared_counts(keys_list: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) int64: voxels shared by each pair of views (the diagonal: each view's own count)."""
    from scipy.sparse import csr_matrix

    sizes = np.array([len(keys) for keys in keys_list], dtype=np.int64)
    if sizes.sum() == 0:
        return np.zeros((len(keys_list), len(keys_list)), dtype=np.int64)
    # Columns are the distinct voxels (their union, merged from the sorted runs); each view's keys
    # are unique, so its row holds 0/1 entries.
    voxels = union_keys(keys_list)
    column = np.concatenate([np.searchsorted(voxels, keys) for keys in keys_list])
    row_start = np.concatenate([[0], np.cumsum(sizes)])
    indicator = csr_matrix((np.ones(len(column), dtype=np.int64), column, row_start),
                           shape=(len(keys_list), len(voxels)))
    return np.asarray((indicator @ indicator.T).toarray(), dtype=np.int64)


def is_connected(matrix: np.ndarray, eps: float, eps_max: float = 1.0) -> bool:
    """Whether the graph with an edge (a, b) wherever eps <= matrix[a, b] <= eps_max is connected.
    An upper bound below 1 leaves out near-duplicate pairs (RAP's 0.8); the diagonal does not matter."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.shape[0] == 0:
        raise ValueError(f"overlap: need a non-empty square overlap matrix, got shape {matrix.shape}")
    edges = (matrix >= eps) & (matrix <= eps_max)
    edges |= edges.T
    # A sample's handful of views: growing the reached set costs microseconds, scipy's graph checks milliseconds.
    reached = np.zeros(len(edges), dtype=bool)
    reached[0] = True
    while True:
        grown = reached | edges[reached].any(axis=0)
        if np.array_equal(grown, reached):
            return bool(reached.all())
        reached = grown


def overlap_subsample(points: np.ndarray, max_points: int | None, rng: np.random.Generator) -> np.ndarray:
    """At most max_points of `points` drawn without replacement (all of them for None or a smaller
    cloud): RAP computes the IoU on <= 20k random points per cloud, which drops sparse voxels."""
    points = np.asarray(points)
    if max_points is None or len(points) <= max_points:
        return points
    return points[np.sort(rng.choice(len(points), size=max_points, replace=False))]
