import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate.stages.views import accumulate_view, reference_offset, view_centre, view_pose


def pose(yaw_deg, translation):
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    out[:3, 3] = translation
    return out


def keyframes(n=3, seed=0):
    rng = np.random.default_rng(seed)
    poses = [pose(7.0 * i, [1.5 * i, 0.3 * i, 0.05 * i]) for i in range(n)]
    points = [rng.uniform(-8, 8, size=(400 + 50 * i, 3)).astype(np.float32) for i in range(n)]
    return points, poses


def world_grid_reference(points, poses, reference, voxel):
    """Centroid per occupied world-grid voxel in float64, sorted by voxel index, in the reference frame."""
    world = np.concatenate([p.astype(np.float64) @ T[:3, :3].T + T[:3, 3] for p, T in zip(points, poses)])
    index = np.floor(world / voxel).astype(np.int64)
    voxels, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
    centroid = np.zeros((len(voxels), 3))
    np.add.at(centroid, inverse.ravel(), world)
    centroid /= counts[:, None]
    T = poses[reference]
    return (centroid - T[:3, 3]) @ T[:3, :3]


def test_submap_is_the_world_grid_centroids_in_the_reference_frame():
    points, poses = keyframes(3)
    view = accumulate_view(points, poses, reference=1, voxel_size=0.5)
    expected = world_grid_reference(points, poses, 1, 0.5)
    assert view.dtype == np.float32 and view.shape == expected.shape
    np.testing.assert_allclose(view, expected, atol=1e-5)


def test_the_grid_is_anchored_in_the_world_not_at_the_cloud_bounds():
    # open3d anchors its grid at the cloud's minimum: a far point would move every voxel border.
    points, poses = keyframes(2)
    moved = [np.concatenate([points[0], [[40.0, 40.0, 40.0]]]).astype(np.float32), points[1]]
    view, with_far_point = accumulate_view(points, poses, 0, 0.5), accumulate_view(moved, poses, 0, 0.5)
    far = np.all(np.isclose(with_far_point, [40.0, 40.0, 40.0], atol=1e-4), axis=1)
    assert far.sum() == 1
    np.testing.assert_array_equal(np.sort(with_far_point[~far], axis=0), np.sort(view, axis=0))


def test_view_is_in_the_reference_sensor_frame():
    # The same world points seen from every keyframe accumulate onto the reference keyframe's view.
    world = np.random.default_rng(2).uniform(-10, 10, size=(300, 3))
    poses = [pose(20.0 * i, [2.0 * i, -1.0 * i, 0.0]) for i in range(3)]
    seen = [(world - T[:3, 3]) @ T[:3, :3] for T in poses]
    view = accumulate_view(seen, poses, reference=2, voxel_size=1e-3)
    np.testing.assert_allclose(np.sort(view, axis=0), np.sort(seen[2], axis=0), atol=1e-4)
    world_again = view.astype(np.float64) @ view_pose(poses, 2)[:3, :3].T + view_pose(poses, 2)[:3, 3]
    np.testing.assert_allclose(np.sort(world_again, axis=0), np.sort(world, axis=0), atol=1e-4)


def test_the_order_of_the_keyframes_does_not_change_a_bit():
    points, poses = keyframes(4)
    order = [2, 0, 3, 1]
    shuffled = accumulate_view([points[i] for i in order], [poses[i] for i in order], order.index(1), 0.5)
    np.testing.assert_array_equal(shuffled, accumulate_view(points, poses, 1, 0.5))


def test_reference_is_the_middle_keyframe_and_pose_and_centre():
    assert [reference_offset(f) for f in (1, 2, 3, 4, 600)] == [0, 1, 1, 2, 300]
    _, poses = keyframes(3)
    np.testing.assert_array_equal(view_pose(poses, 1), poses[1])
    points = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_allclose(view_centre(points, pose(90.0, [10.0, 0.0, 0.0])), [10.0, 2.0, 0.0], atol=1e-12)


def test_bad_input_is_rejected():
    points, poses = keyframes(2)
    with pytest.raises(ValueError, match="2 point clouds but 1 poses"):
        accumulate_view(points, poses[:1], 0, 0.5)
    with pytest.raises(ValueError, match="outside"):
        accumulate_view(points, poses, 2, 0.5)
    with pytest.raises(ValueError, match="positive"):
        accumulate_view(points, poses, 0, 0.0)
    with pytest.raises(ValueError, match=r"keyframe 1 .* shape"):
        accumulate_view([points[0], points[1][:, :2]], poses, 0, 0.5)
    with pytest.raises(ValueError, match="at least one"):
        reference_offset(0)
    with pytest.raises(ValueError, match="empty"):
        view_centre(np.zeros((0, 3)), np.eye(4))
