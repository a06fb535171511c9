"""Views of a sample: a scan view is one keyframe (F = 1), a submap view F consecutive keyframes
accumulated in the sensor frame of one of them (the middle one) and voxelized at v_d.

The view's pose (world-from-view) is the reference keyframe's pose, so its points, keypoints and
pose stay consistent: world point = view_pose @ view point.

A submap's voxel grid is anchored in the world frame (voxel i covers [i v_d, (i + 1) v_d) on each
axis), not at the accumulated cloud's bounds as open3d's voxel_down_sample anchors it, and each
voxel's point sum is kept in fixed point (integers, v_d / 2^32 per unit, relative to the voxel's
corner). Integer sums are associative, so a view is the merge of any split of its keyframes' voxel
sums into parts, to the last bit: the sample stage unites cached blocks of keyframes
(stages.view_blocks) instead of re-voxelizing F keyframes for every view. A view's points are its
voxels' centroids in the order of their world keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .overlap import pack_voxel_index, unpack_voxel_index

_FRACTION_BITS = 32  # fixed-point units per voxel edge: sums stay exact below 2^31 points per voxel


def reference_offset(length: int) -> int:
    """Position, within a view's F keyframes, of the keyframe whose frame the view is expressed in."""
    if length < 1:
        raise ValueError(f"views: a view needs at least one keyframe, got {length}")
    return length // 2


def view_pose(poses: Sequence[np.ndarray], reference: int) -> np.ndarray:
    """(4, 4) float64 world-from-view of a view whose keyframes have world-from-sensor `poses`."""
    if not 0 <= reference < len(poses):
        raise ValueError(f"views: reference {reference} is outside the view's {len(poses)} keyframes")
    return np.array(poses[reference], dtype=np.float64)


@dataclass(frozen=True)
class VoxelSums:
    """Occupied world-grid voxels of some keyframes: sorted unique keys, per voxel the fixed-point sum of
    its points' offsets from the voxel's corner and their number."""

    keys: np.ndarray  # (V,) int64, sorted unique (overlap.pack_voxel_index of the world voxel index)
    sums: np.ndarray  # (V, 3) int64
    counts: np.ndarray  # (V,) int64

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes + self.counts.nbytes


def keyframe_voxel_sums(points: np.ndarray, pose: np.ndarray, voxel_size: float) -> VoxelSums:
    """VoxelSums of one keyframe's (P, 3) sensor-frame points with world-from-sensor `pose`."""
    if voxel_size <= 0:
        raise ValueError(f"views: voxel_size must be positive, got {voxel_size}")
    if np.ndim(points) != 2 or np.shape(points)[1] != 3:
        raise ValueError(f"views: a keyframe's points have shape {np.shape(points)}, expected (P, 3)")
    pose = np.asarray(pose, dtype=np.float64)
    scaled = (np.asarray(points, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]) / voxel_size
    index = np.floor(scaled)
    fraction = np.minimum(((scaled - index) * 2.0**_FRACTION_BITS).astype(np.int64), (1 << _FRACTION_BITS) - 1)
    keys = pack_voxel_index(index.astype(np.int64), voxel_size)
    return _reduce(keys, fraction, np.ones(len(keys), dtype=np.int64), kind="quicksort")


def merge_voxel_sums(parts: Sequence[VoxelSums]) -> VoxelSums:
    """The VoxelSums of the union of the parts' keyframes (parts of disjoint keyframe sets)."""
    if len(parts) == 1:
        return parts[0]
    if len(parts) == 0:
        return VoxelSums(np.empty(0, np.int64), np.empty((0, 3), np.int64), np.empty(0, np.int64))
    # The parts are sorted runs: a stable sort merges them in about linear time.
    return _reduce(np.concatenate([p.keys for p in parts]), np.concatenate([p.sums for p in parts]),
                   np.concatenate([p.counts for p in parts]), kind="stable")


def _reduce(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray, kind: str) -> VoxelSums:
    order = np.argsort(keys, kind=kind)
    keys, sums, counts = keys[order], sums[order], counts[order]
    first = np.empty(len(keys), dtype=bool)
    first[:1] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    if len(starts) == len(keys):
        return VoxelSums(keys, sums, counts)
    return VoxelSums(keys[starts], np.add.reduceat(sums, starts, axis=0), np.add.reduceat(counts, starts))


def view_points(sums: VoxelSums, world_from_view: np.ndarray, voxel_size: float) -> np.ndarray:
    """(V, 3) float32: the voxels' centroids, in the frame whose world-from-frame pose is given."""
    corner = unpack_voxel_index(sums.keys).astype(np.float64)
    centroid = (corner + sums.sums / sums.counts[:, None] / 2.0**_FRACTION_BITS) * voxel_size
    pose = np.asarray(world_from_view, dtype=np.float64)
    return ((centroid - pose[:3, 3]) @ pose[:3, :3]).astype(np.float32)


def accumulate_view(
    points_list: Sequence[np.ndarray], poses: Sequence[np.ndarray], reference: int, voxel_size: float
) -> np.ndarray:
    """(V, 3) float32: the keyframes' points (each (P_i, 3) in its own sensor frame, world-from-sensor
    pose poses[i]) voxelized on the world grid at `voxel_size` (centroid per occupied voxel), in the
    sensor frame of keyframe `reference`. From scratch; stages.view_blocks gives the same bits from
    cached blocks."""
    if len(points_list) != len(poses):
        raise ValueError(f"views: {len(points_list)} point clouds but {len(poses)} poses")
    if voxel_size <= 0:
        raise ValueError(f"views: voxel_size must be positive, got {voxel_size}")
    world_from_reference = view_pose(poses, reference)
    for i, points in enumerate(points_list):
        if np.ndim(points) != 2 or np.shape(points)[1] != 3:
            raise ValueError(f"views: keyframe {i} of the view has points of shape {np.shape(points)}, expected (P, 3)")
    sums = merge_voxel_sums([keyframe_voxel_sums(p, T, voxel_size) for p, T in zip(points_list, poses)])
    return view_points(sums, world_from_reference, voxel_size)


def view_centre(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(3,) float64 world-frame centroid of a view's points (in the view frame, world-from-view pose)."""
    if len(points) == 0:
        raise ValueError("views: the centre of an empty view is undefined")
    pose = np.asarray(pose, dtype=np.float64)
    return pose[:3, :3] @ np.asarray(points, dtype=np.float64).mean(axis=0) + pose[:3, 3]
