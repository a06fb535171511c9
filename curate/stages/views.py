"""Views of a sample: a scan view is one keyframe (F = 1), a submap view F consecutive keyframes
accumulated in the sensor frame of one of them (the middle one) and voxelized at v_d.

The view's pose (world-from-view) is the reference keyframe's pose, so its points, keypoints and
pose stay consistent: world point = view_pose @ view point.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rap_model.features.keypoints import voxel_downsample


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


def accumulate_view(
    points_list: Sequence[np.ndarray], poses: Sequence[np.ndarray], reference: int, voxel_size: float
) -> np.ndarray:
    """(P, 3) float32: the keyframes' points (each (P_i, 3) in its own sensor frame, world-from-sensor
    pose poses[i]) in the sensor frame of keyframe `reference`, voxelized at `voxel_size` (centroid
    per occupied voxel). Peak memory is the view's points in float64, once."""
    if len(points_list) != len(poses):
        raise ValueError(f"views: {len(points_list)} point clouds but {len(poses)} poses")
    if voxel_size <= 0:
        raise ValueError(f"views: voxel_size must be positive, got {voxel_size}")
    world_from_reference = view_pose(poses, reference)
    for i, points in enumerate(points_list):
        if np.ndim(points) != 2 or np.shape(points)[1] != 3:
            raise ValueError(f"views: keyframe {i} of the view has points of shape {np.shape(points)}, expected (P, 3)")
    sizes = [len(points) for points in points_list]
    accumulated = np.empty((sum(sizes), 3), dtype=np.float64)
    offset = 0
    for i, (points, pose, size) in enumerate(zip(points_list, poses, sizes)):
        chunk = accumulated[offset : offset + size]
        if i == reference:
            # Exact identity: inv(T) @ T is not, and would move points across voxel borders.
            chunk[:] = points
        else:
            reference_from_sensor = np.linalg.solve(world_from_reference, np.asarray(pose, dtype=np.float64))
            np.matmul(points, reference_from_sensor[:3, :3].T, out=chunk)
            chunk += reference_from_sensor[:3, 3]
        offset += size
    return voxel_downsample(accumulated, voxel_size)


def view_centre(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(3,) float64 world-frame centroid of a view's points (in the view frame, world-from-view pose)."""
    if len(points) == 0:
        raise ValueError("views: the centre of an empty view is undefined")
    pose = np.asarray(pose, dtype=np.float64)
    return pose[:3, :3] @ np.asarray(points, dtype=np.float64).mean(axis=0) + pose[:3, 3]
